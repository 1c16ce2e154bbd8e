"""A generated network of double-track lines: configs in ``DIR/lines/``, ``DIR/network.yaml``.

``lubtwin network generate --lines 40 --seed S --out DIR`` writes, deterministic for a seed
(only ``random.Random(seed).random()`` is drawn, a sequence Python keeps stable, and the YAML
is written in a fixed key order, so two runs give the same bytes):

- ``DIR/consists/``: copies of the shipped consists the lines run (``configs/consists``);
- ``DIR/lines/<id>.yaml``: one line each, track ``T1`` with its own geometry and ``T2``
  ``reverse_of`` it (double track, one running direction each);
- ``DIR/network.yaml``: the manifest (``services.tools.network.manifest``).

Every choice below is an **assumption** (synthetic network, no railway's data); the
distributions are meant to look like a regional/suburban network, not to match one:

- **Route length**: stratified uniform over 20–80 km (one draw in each of ``n`` equal
  strata, shuffled), so 40 lines sum to about 2,000 km; rounded to 100 m.
- **Rolling stock and speed**: half the lines (one draw each) run the Medellín 3-car metro
  (80 km/h, seed 001), the others seed 000's 4-car EMU at a line speed of 100 or 120 km/h.
- **Alignment**: 300 m of tangent at each end (terminal stations), then tangents of
  ``150 m + Exp(mean 650 m)`` between curves; a curve's radius is log-uniform over
  250–4000 m (half of them below seed 000's 1000 m threshold), its circular part uniform
  80–500 m, each transition ``30 + 0.1 R`` m capped at 120 m, turning left or right with equal
  odds. Cant: two thirds of the equilibrium cant ``11.8 V²/R`` (mm; V km/h, R m: the usual
  ``e v² / (g R)`` with e = 1500 mm) rounded to 5 mm and capped at 150 mm (a common
  maximum); the speed profile's cant-deficiency cap does the rest (``twin.speed``).
- **Stations** every 2–5 km (uniform), dwell 30 s (45 s at the termini).
- **Gradients**: sections of 3–10 km at a uniform −12…+12 ‰.
- **Lubricators**: seed 000's placement rule (``twin.placement``: a unit where every curve
  under 1000 m starts, another every 500 m inside it) read on the circular arc, as listed
  lubricators: the first 15 m past the entry transition (``ARC_OFFSET_M``), more every 500 m
  while the applicator stays on the arc (never, with arcs of at most 500 m); the demo line's
  flange greasers: the thesis' pulses controller "2×3" (seed 001), a 2 m applicator, a
  25 kg reservoir. They pump onto the rail, and the model's wheels take up rail grease only in
  flange contact (seed 000 §2), so an applicator must lie where the flange touches: 15 m into
  the *curve* (the rule's ``offset_m``, as before) put it 15 m into a 55-120 m transition,
  where the guiding force crosses the flange-contact threshold (``twin.contact``). There a
  unit's grease was used or left on the rail depending on which segment the contact's onset
  fell in (0, 50 or 100 % of the 2 m applicator at dx 0.5, 1, 2 m): single lines moved by up
  to 10 % between 1 m and 2 m segments, and on some lines half the units lay wholly out of
  contact (docs/transport.md, "Generated lines").
- **Traffic**: service 05:00–23:30 local; a peak headway ``h`` drawn uniformly in 2.5–3.5 min
  for 06:30–09:00 and 16:00–19:00, ``1.5 h`` 09:00–16:00, ``2 h`` before 06:30 and ``2.5 h``
  after 19:00, on both tracks (T2 offset by ``h / 2``), trains circulating with a 6 min
  turnaround: about 250 departures per track, about 20,000 passages over 40 lines.
- **Losses**: the demo line's assumptions (``configs/lines/demo.yaml``): 0.002/m off
  contact, rail ageing with a 24 h time constant.
"""

import copy
import math
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from schemas.loading import CONFIG_DIR, ConfigError, load_line
from services.tools.network.manifest import (
    MANIFEST,
    NetworkDaemon,
    NetworkError,
    NetworkLine,
    NetworkManifest,
    dump_manifest,
)
from twin.placement import line_lubricators

GENERATOR = "lubtwin network generate 2"
"""Names the generator and its version in the manifest (bump when the output changes)."""

MAX_LINES = 400
"""Most lines ``generate_network`` makes (a bound on the work a command line can ask)."""

CONSISTS = {
    "metro_3car": "metro_3car_medellin.yaml",
    "emu_4car": "emu_4car_seed000.yaml",
}
"""The shipped consists the network runs: id -> file in ``configs/consists``."""

END_TANGENT_M = 300.0
TANGENT_MIN_M, TANGENT_MEAN_M = 150.0, 650.0
RADIUS_MIN_M, RADIUS_MAX_M = 250.0, 4000.0
ARC_MIN_M, ARC_MAX_M = 80.0, 500.0
CANT_MAX_MM = 150.0
STATION_MIN_M, STATION_MAX_M = 2000.0, 5000.0
GRADIENT_MIN_M, GRADIENT_MAX_M, GRADIENT_MAX_PERMILLE = 3000.0, 10000.0, 12.0
PEAK_HEADWAY_MIN = (2.5, 3.5)
TURNAROUND_MIN = 6.0
TRANSITION_BASE_M, TRANSITION_PER_RADIUS, TRANSITION_MAX_M = 30.0, 0.1, 120.0
LUBRICATION_RADIUS_BELOW_M, LUBRICATOR_SPACING_M = 1000.0, 500.0
"""Seed 000's placement rule: a unit in every curve under 1000 m, another every 500 m."""
ARC_OFFSET_M = 15.0
"""How far past a curve's entry transition its first lubricator sits (m; assumption: on the
arc, where the flange is in contact whatever the segment length, not at the contact's onset)."""
APPLICATOR_LENGTH_M = 2.0
"""A unit's applicator (m; the demo line's Hy-Power bars)."""
LUBRICATOR = {
    "controller": {"type": "pulses", "pulses": 2, "every_n_trains": 3,
                   "pulse_volume_cm3": 1.4, "grease_density_g_cm3": 0.9},
    "applicator_length_m": APPLICATOR_LENGTH_M,
    "reservoir": {"capacity_kg": 25.0, "low_level_kg": 2.5},
}
"""Every generated unit: the demo line's flange greasers (thesis seed 001's "2×3" pulses)."""


@dataclass(frozen=True)
class NetworkSettings:
    """What to generate: how many lines, their length range, daemons, time zone."""

    lines: int = 40
    min_km: float = 20.0
    max_km: float = 80.0
    daemons: int = 4
    time_zone: str = "Europe/Berlin"
    name: str = "network"


class _Draw:
    """Only ``Random.random()`` is drawn: its sequence is stable across Python versions."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def uniform(self, low: float, high: float) -> float:
        return low + (high - low) * self.rng.random()

    def exponential(self, mean: float) -> float:
        return -mean * math.log(1.0 - self.rng.random())

    def chance(self, p: float) -> bool:
        return self.rng.random() < p

    def shuffled(self, items: list[int]) -> list[int]:
        out = list(items)
        for i in range(len(out) - 1, 0, -1):  # Fisher-Yates on our own draws
            j = min(int(self.rng.random() * (i + 1)), i)
            out[i], out[j] = out[j], out[i]
        return out


def generate_network(out: Path, *, seed: int = 0, settings: NetworkSettings | None = None) -> NetworkManifest:
    """Write the network into ``out`` (module docstring); the manifest written."""
    s = settings or NetworkSettings()
    if not 1 <= s.lines <= MAX_LINES:
        raise NetworkError(f"--lines must be within 1..{MAX_LINES}, got {s.lines}")
    if not 10.0 <= s.min_km <= s.max_km <= 500.0:
        raise NetworkError(f"line lengths {s.min_km}-{s.max_km} km: expected 10 <= min <= max <= 500")
    if not 1 <= s.daemons <= s.lines:
        raise NetworkError(f"--daemons must be within 1..{s.lines} (the lines), got {s.daemons}")
    out = Path(out)
    if (out / MANIFEST).exists() or (out / "lines").exists():
        raise NetworkError(f"{out} already holds a network: give an empty or new directory")
    draw = _Draw(seed)
    strata = draw.shuffled(list(range(s.lines)))
    lengths_m = [
        round((s.min_km + (s.max_km - s.min_km) * (k + draw.rng.random()) / s.lines) * 10) * 100.0
        for k in strata
    ]
    (out / "lines").mkdir(parents=True)
    (out / "consists").mkdir()
    for file in CONSISTS.values():
        shutil.copyfile(CONFIG_DIR / "consists" / file, out / "consists" / file)
    width = len(str(s.lines))
    entries: list[dict[str, Any]] = []
    for number, length_m in enumerate(lengths_m, start=1):
        line_id = f"n{number:0{max(2, width)}d}"
        config = _line(line_id, length_m, draw, s)
        path = out / "lines" / f"{line_id}.yaml"
        text = yaml.safe_dump(config, sort_keys=False, width=120, default_flow_style=None)
        path.write_text(_header(line_id, seed) + text, encoding="utf-8")
        try:
            loaded = load_line(path)
            lubricators = len(line_lubricators(loaded))
        except (ConfigError, ValueError) as exc:  # a bug of this generator, never the user's
            raise NetworkError(f"generated line {line_id} does not validate: {exc}") from None
        entries.append({"id": line_id, "file": f"lines/{line_id}.yaml", "length_km": length_m / 1000,
                        "tracks": ("T1", "T2"), "track_km": 2 * length_m / 1000,
                        "lubricators": lubricators})
    daemons = _share(entries, s.daemons)
    manifest = NetworkManifest(
        network=s.name, seed=seed, generator=GENERATOR,
        description=f"{s.lines} generated double-track lines of {s.min_km:g}-{s.max_km:g} km "
        "(synthetic: services/tools/network/generate.py)",
        route_km=round(sum(lengths_m) / 1000, 1), track_km=round(2 * sum(lengths_m) / 1000, 1),
        lines=tuple(NetworkLine(**e) for e in entries), daemons=daemons,
    )
    (out / MANIFEST).write_text(dump_manifest(manifest), encoding="utf-8")
    return manifest


def _share(entries: list[dict[str, Any]], count: int) -> tuple[NetworkDaemon, ...]:
    """Lines to daemons, longest first onto the least loaded (ties: the lower number)."""
    loads = [0.0] * count
    served: list[list[str]] = [[] for _ in range(count)]
    for entry in sorted(entries, key=lambda e: (-e["track_km"], e["id"])):
        k = min(range(count), key=lambda i: (loads[i], i))
        loads[k] += entry["track_km"]
        served[k].append(entry["id"])
        entry["daemon"] = f"d{k + 1}"
    return tuple(NetworkDaemon(id=f"d{k + 1}", lines=tuple(sorted(served[k])),
                               track_km=round(loads[k], 1)) for k in range(count))


def _header(line_id: str, seed: int) -> str:
    return (f"# Line {line_id} of a generated network (seed {seed}): synthetic throughout.\n"
            "# Distributions and assumptions: services/tools/network/generate.py (module docs).\n")


def _line(line_id: str, length_m: float, draw: _Draw, s: NetworkSettings) -> dict[str, Any]:
    metro = draw.chance(0.5)
    consist = "metro_3car" if metro else "emu_4car"
    speed_kmh = 80.0 if metro else (100.0 if draw.chance(0.5) else 120.0)
    peak = round(draw.uniform(*PEAK_HEADWAY_MIN), 1)
    curves = _curves(length_m, speed_kmh, draw)
    return {
        "id": line_id,
        "name": f"Generated line {line_id}",
        "description": f"Generated double-track line, {length_m / 1000:g} km, {consist} at "
        f"{speed_kmh:g} km/h.",
        "synthetic": "Everything: alignment, stations, gradients, timetable "
        "(services/tools/network/generate.py).",
        "segment_length_m": 1.0,
        "consists": [f"../consists/{CONSISTS[consist]}"],
        "tracks": [
            {"id": "T1", "length_m": length_m, "line_speed_kmh": speed_kmh,
             "curves": curves,
             "gradients": _gradients(length_m, draw),
             "stations": _stations(length_m, draw)},
            {"id": "T2", "reverse_of": "T1"},
        ],
        "lubricators": _lubricators(curves, length_m),
        "traffic": {
            "time_zone": s.time_zone,
            "periods": [
                {"start": "05:00", "end": "06:30", "headway_min": round(2.0 * peak, 1)},
                {"start": "06:30", "end": "09:00", "headway_min": peak},
                {"start": "09:00", "end": "16:00", "headway_min": round(1.5 * peak, 1)},
                {"start": "16:00", "end": "19:00", "headway_min": peak},
                {"start": "19:00", "end": "23:30", "headway_min": round(2.5 * peak, 1)},
            ],
            "runs": [
                {"track": "T1", "direction": "forward", "consists": [consist]},
                {"track": "T2", "direction": "forward", "consists": [consist],
                 "offset_min": round(peak / 2, 1)},
            ],
            "turnaround_min": TURNAROUND_MIN,
        },
        "parameters": {
            "transport": {"off_contact_loss_per_m": 0.002, "rail_ageing_time_constant_h": 24.0},
        },
    }


def _curves(length_m: float, speed_kmh: float, draw: _Draw) -> list[dict[str, Any]]:
    curves: list[dict[str, Any]] = []
    at = END_TANGENT_M + draw.uniform(0.0, TANGENT_MEAN_M)
    while True:
        radius = RADIUS_MIN_M * (RADIUS_MAX_M / RADIUS_MIN_M) ** draw.rng.random()
        arc = draw.uniform(ARC_MIN_M, ARC_MAX_M)
        transition = min(TRANSITION_MAX_M, TRANSITION_BASE_M + TRANSITION_PER_RADIUS * radius)
        turns = "left" if draw.chance(0.5) else "right"
        gap = TANGENT_MIN_M + draw.exponential(TANGENT_MEAN_M)
        start, end = round(at), round(at + arc + 2 * transition)
        if end > length_m - END_TANGENT_M:
            return curves
        cant = min(CANT_MAX_MM, 5.0 * round((2 / 3) * 11.8 * speed_kmh**2 / radius / 5.0))
        curves.append({"id": f"C{len(curves) + 1}", "start_m": float(start), "end_m": float(end),
                       "radius_m": float(round(radius)), "turns": turns, "cant_mm": cant,
                       "transition_m": float(round(transition))})
        at = end + gap


def _lubricators(curves: list[dict[str, Any]], length_m: float) -> list[dict[str, Any]]:
    """Seed 000's rule on the circular arcs (module docs), on T1 and on T2 (T1 mirrored).

    On T2 a curve ``[start, end]`` of T1 is ``[L - end, L - start]``, turning the other way
    (``twin.geometry``); its transitions are the same length, so its arc starts at
    ``L - end + transition``.
    """
    units: dict[str, list[dict[str, Any]]] = {"T1": [], "T2": []}
    for curve in curves:
        if curve["radius_m"] >= LUBRICATION_RADIUS_BELOW_M:
            continue
        transition = curve["transition_m"]
        outer_t1 = "right" if curve["turns"] == "left" else "left"  # kappa > 0 bends left
        for track, start, outer in (
            ("T1", curve["start_m"], outer_t1),
            ("T2", length_m - curve["end_m"], "left" if outer_t1 == "right" else "right"),
        ):
            arc_end = start + curve["end_m"] - curve["start_m"] - transition
            chainage = start + transition + ARC_OFFSET_M
            number = 1
            while chainage + APPLICATOR_LENGTH_M <= arc_end:
                units[track].append({
                    "id": f"{track}-{curve['id']}-{number}", "track": track,
                    "chainage_m": float(chainage), "rails": [outer],
                    **copy.deepcopy(LUBRICATOR),  # no shared objects: no YAML anchors
                })
                chainage += LUBRICATOR_SPACING_M
                number += 1
    return units["T1"] + sorted(units["T2"], key=lambda u: u["chainage_m"])


def _stations(length_m: float, draw: _Draw) -> list[dict[str, Any]]:
    stations = [{"name": "S1", "chainage_m": 40.0, "dwell_s": 45.0}]
    at = 40.0 + draw.uniform(STATION_MIN_M, STATION_MAX_M)
    while at < length_m - STATION_MIN_M:
        stations.append({"name": f"S{len(stations) + 1}", "chainage_m": float(round(at)),
                         "dwell_s": 30.0})
        at += draw.uniform(STATION_MIN_M, STATION_MAX_M)
    stations.append({"name": f"S{len(stations) + 1}", "chainage_m": length_m - 40.0, "dwell_s": 45.0})
    return stations


def _gradients(length_m: float, draw: _Draw) -> list[dict[str, Any]]:
    sections: list[dict[str, Any]] = []
    at = 0.0
    while at < length_m:
        end = min(length_m, at + round(draw.uniform(GRADIENT_MIN_M, GRADIENT_MAX_M)))
        if length_m - end < GRADIENT_MIN_M / 2:
            end = length_m
        permille = round(draw.uniform(-GRADIENT_MAX_PERMILLE, GRADIENT_MAX_PERMILLE), 1)
        sections.append({"start_m": at, "end_m": end, "permille": permille})
        at = end
    return sections
