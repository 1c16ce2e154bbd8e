"""The offline simulator: seed 000's scenarios on any line (``lubtwin simulate``).

Seed 000 §3 runs five passages of one train over a track with every lubrication point
active on every passage ("all"), and again with only the first train lubricated ("first").
Here the same runs on every track of a line, in its running direction:

- passages: ``--trains`` N per track, of the first consist of the traffic run on that track
  (or ``--consist``), entering a fixed reference day's first service period, spaced by the
  shortest headway of the traffic pattern (plus the run's offset) — monotone, plausible
  times; the physics does not depend on them;
- grease: the dispenses the lubricators' controllers generate for each passage
  (``twin.controllers.controller_dispenses``; SPEC §5 "Where lubricant comes from") — on every
  passage (``all``) or only on the first passage of each track (``first``). A controller
  that fires every N-th train (the demo line's pulses, "2×3") fires on the N-th passage
  only, so ``first`` gives no grease there unless N = 1;
- outputs, in the output folder: ``result.npz`` (per-segment records), ``summary.json``
  (per passage: lubricator zones, curves, mass balance; ``twin.summary``) and PNG figures in
  the style of seed 000's Figures 4-7 (``services.tools.figures``).

Library functions log; ``command`` (the CLI) prints the report.
"""

import argparse
import datetime as dt
import json
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from schemas.loading import load_line, resolve_line_path
from twin.controllers import controller_dispenses
from twin.events import Dispense, Passage
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.model import PassageResult, RailResult, TwinModel
from twin.results import RunResults
from twin.summary import (
    curve_summaries,
    lubricated_length_m,
    rail_balance,
    zone_summaries,
)

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
RailKey = tuple[str, str]
Lubricate = Literal["all", "first"]

SCENARIOS: tuple[Lubricate, ...] = ("all", "first")
REFERENCE_DAY = dt.date(2025, 1, 6)
"""Service day the simulated passages run on (a fixed day: outputs are reproducible)."""
NS_PER_S = 1_000_000_000
DETAIL_WINDOW_M = (-20.0, 400.0)
"""Window of the detail figures around the first lubrication point (m), as seed 000 Fig. 5-7."""
PROGRESS_MIN_PASSAGES = 20
"""Runs with fewer passages show no progress bar."""


class SimulationError(ValueError):
    """A simulation that cannot run as asked; the message says what was wrong and expected."""


# ----- planning ------------------------------------------------------------------------


def consist_for_track(line: LineModel, track: str, consist: str | None = None) -> str:
    """Pick the consist run on ``track``: ``consist``, else the first of its traffic run.

    A track without a traffic run gets the line's first consist.
    """
    known = [c.id for c in line.config.consists]
    if consist is not None:
        if consist not in known:
            raise SimulationError(f"unknown consist {consist!r}: expected one of {known}")
        return consist
    for run in line.config.traffic.runs:
        if run.track == track:
            return run.consists[0]
    return known[0]


def plan_passages(
    line: LineModel, trains: int, consist: str | None = None
) -> dict[str, list[Passage]]:
    """``trains`` forward passages per track, entering every shortest headway (SPEC §3)."""
    if trains < 1:
        raise SimulationError(f"--trains must be at least 1, got {trains}")
    pattern = line.config.traffic
    zone = pattern.zone
    first_period = min(pattern.periods, key=lambda p: p.start)
    start = dt.datetime.combine(REFERENCE_DAY, first_period.start, tzinfo=zone)
    headway = dt.timedelta(minutes=min(p.headway_min for p in pattern.periods))
    plans: dict[str, list[Passage]] = {}
    for track in line.geometry:
        consist_id = consist_for_track(line, track, consist)
        offset_min = next((r.offset_min for r in pattern.runs if r.track == track), 0.0)
        run_time_s = line.contact(track, "forward", consist_id).speed.run_time_s
        passages = []
        for k in range(trains):
            entry = start + dt.timedelta(minutes=offset_min) + k * headway
            entry_ns = int(round(entry.timestamp())) * NS_PER_S
            train = f"{track}-sim-{k + 1:04d}"
            passages.append(
                Passage(
                    event_id=f"{line.id}/simulate/{train}",
                    track=track,
                    consist=consist_id,
                    train_id=train,
                    entry_time_ns=entry_ns,
                    exit_time_ns=entry_ns + int(round(run_time_s * NS_PER_S)),
                    direction="forward",
                )
            )
        plans[track] = passages
    return plans


def scenario_dispenses(
    model: TwinModel, passage: Passage, index_on_track: int, lubricate: Lubricate
) -> list[Dispense]:
    """Dispenses of a passage by the controllers: all passages, or the first of each track."""
    if lubricate == "first" and index_on_track > 0:
        return []
    return controller_dispenses(model, passage)


# ----- recording -----------------------------------------------------------------------


def _track_order(values: FloatArray, reverse: bool) -> FloatArray:
    """Columns of a travel-order contact array in track chainage order."""
    return np.ascontiguousarray(values[..., ::-1]) if reverse else values


@dataclass
class RailRecord:
    """Everything recorded on one rail, arrays passages × segments in track chainage order.

    Masses in mg, energies in J, wear in µg, mu dimensionless (NaN where the recorded wheel
    is not in flange contact). ``first``/``last`` wheel: the first and the last flange-contact
    wheel of the train on this rail (seed 000 Figures 4-7), indices in ``recorded_wheels``.
    """

    track: str
    rail: str
    chainage_m: FloatArray
    q_max_j: FloatArray  # wheels × segments, frictional energy at mu = 1 (J)
    flange_wheels: tuple[int, ...]
    recorded_wheels: tuple[int, ...]
    series: dict[str, FloatArray]
    wheel_exit_mg: FloatArray  # per passage, carried off the track's end (mg)
    dose_passage: list[int] = field(default_factory=list)
    dose_wheel: list[int] = field(default_factory=list)
    dose_segment: list[int] = field(default_factory=list)
    dose_mg: list[float] = field(default_factory=list)

    SERIES = (
        "rail_deposit_mg", "rail_mg", "first_wheel_mu", "first_wheel_mg", "last_wheel_mu",
        "last_wheel_mg", "energy_j", "dry_energy_j", "consumed_mg", "wear_ug", "dry_wear_ug",
    )

    @classmethod
    def allocate(cls, model: TwinModel, passage: Passage, rail: str, passages: int) -> "RailRecord":
        """Preallocated records of ``passages`` passages of ``passage``'s type on ``rail``."""
        geometry = model.line.geometry[passage.track]
        contact = model.passage_contact(passage)
        rail_contact = contact.rails[rail]
        wheels = rail_contact.flange_wheels
        shape = (passages, geometry.n_segments)
        series = {
            name: np.full(shape, np.nan) if name.endswith("_mu") else np.zeros(shape)
            for name in cls.SERIES
        }
        return cls(
            track=passage.track,
            rail=rail,
            chainage_m=geometry.centres_m,
            q_max_j=_track_order(rail_contact.q_max_j, contact.reverse),
            flange_wheels=wheels,
            recorded_wheels=(wheels[0], wheels[-1]) if wheels else (),
            series=series,
            wheel_exit_mg=np.zeros(passages),
        )

    def record(self, k: int, result: RailResult, rail_mg_after: FloatArray) -> None:
        """Store passage ``k``'s result and the rail state after it."""
        s = self.series
        s["rail_deposit_mg"][k] = result.rail_deposit_mg
        s["rail_mg"][k] = rail_mg_after
        s["energy_j"][k] = result.energy_j
        s["dry_energy_j"][k] = result.dry_energy_j
        s["consumed_mg"][k] = result.consumed_mg
        s["wear_ug"][k] = result.wear_ug
        s["dry_wear_ug"][k] = result.dry_wear_ug
        if result.recorded_wheels:
            first, last = _record_rows(result.recorded_wheels)
            s["first_wheel_mu"][k] = result.records_mu[first]
            s["first_wheel_mg"][k] = result.records_wheel_mg[first]
            s["last_wheel_mu"][k] = result.records_mu[last]
            s["last_wheel_mg"][k] = result.records_wheel_mg[last]
        self.wheel_exit_mg[k] = result.wheel_exit_mg
        for wheel, segment, mass_mg in result.wheel_doses:
            self.dose_passage.append(k)
            self.dose_wheel.append(wheel)
            self.dose_segment.append(segment)
            self.dose_mg.append(mass_mg)

    def arrays(self) -> dict[str, npt.NDArray[Any]]:
        """Return the records as named arrays (``result.npz`` keys without ``<track>.<rail>.``)."""
        return {
            "q_max_j": self.q_max_j,
            "chainage_m": self.chainage_m,
            "dose_passage": np.asarray(self.dose_passage, dtype=np.int64),
            "dose_wheel": np.asarray(self.dose_wheel, dtype=np.int64),
            "dose_segment": np.asarray(self.dose_segment, dtype=np.int64),
            "dose_mg": np.asarray(self.dose_mg, dtype=np.float64),
            "wheel_exit_mg": self.wheel_exit_mg,
            **self.series,
        }


def _record_rows(recorded: tuple[int, ...]) -> tuple[int, int]:
    """Rows of ``records_*`` holding the first and the last recorded wheel.

    With a single flange-contact wheel ``recorded_wheels`` is ``(w, w)`` and the kernel fills
    only the last row (it maps wheel -> row, so the second entry wins); both are that row.
    """
    last = len(recorded) - 1
    return (last, last) if recorded[0] == recorded[-1] else (0, last)


# ----- running -------------------------------------------------------------------------


@dataclass
class Simulation:
    """A finished run: the model after it, the records and the per-passage summaries."""

    line: LineModel
    config_path: Path
    lubricate: Lubricate
    trains: int
    plans: dict[str, list[Passage]]
    model: TwinModel
    records: dict[RailKey, RailRecord]
    passages: list[dict[str, Any]]
    results: RunResults  # sums over the run, grease per lubricator, cumulative balances

    @property
    def dispensed_g(self) -> dict[str, float]:
        """Grease each lubricator fired over the run (g)."""
        return self.results.grease_g

    @property
    def scenario(self) -> dict[str, Any]:
        """What was simulated, JSON-serialisable."""
        return {
            "name": self.lubricate,
            "lubricate": self.lubricate,
            "description": (
                "seed 000 §3: lubricators active on every passage" if self.lubricate == "all"
                else "seed 000 §3: lubricators active on the first passage of each track only"
            ),
            "trains": self.trains,
            "direction": "forward",
            "consists": {t: p[0].consist for t, p in self.plans.items()},
            "dispenses": "twin.controllers.controller_dispenses",
        }


def run_simulation(
    line: LineModel,
    *,
    config_path: Path,
    trains: int = 5,
    lubricate: Lubricate = "all",
    consist: str | None = None,
    progress: Callable[[], None] | None = None,
) -> Simulation:
    """Run the scenario on a fresh twin of ``line``; ``progress`` is called per passage."""
    if lubricate not in SCENARIOS:
        raise SimulationError(f"--lubricate must be one of {list(SCENARIOS)}, got {lubricate!r}")
    plans = plan_passages(line, trains, consist)
    model = TwinModel(line)
    # Counting controllers (every N-th train) start primed, so that the first passage gets
    # a shot: seed 000's scenarios lubricate passage 1 in both "all" and "first".
    for lub_id, lub in model.settings.items():
        model.trains_seen[lub_id] = lub.controller.every_n_trains - 1
    records = {
        (track, rail): RailRecord.allocate(model, passages[0], rail, trains)
        for track, passages in plans.items()
        for rail in RAILS
    }
    order = sorted(
        ((p, k) for passages in plans.values() for k, p in enumerate(passages)),
        key=lambda item: (item[0].exit_time_ns, item[0].track, item[0].event_id),
    )
    summaries = []
    results = RunResults.empty(line, lubricators=line.lubricators)
    for index, (passage, k) in enumerate(order):
        before = {rail: float(model.rail_mg(passage.track, rail).sum()) for rail in RAILS}
        dispenses = scenario_dispenses(model, passage, k, lubricate)
        result = model.apply_passage(passage, dispenses)
        for dispense in dispenses:
            results.add_dispense(dispense.lubricator, dispense.mass_g)
        results.tracks[passage.track].add_passage(result)
        summaries.append(
            _passage_summary(model, records, results, result, index, k, before, dispenses)
        )
        log.debug("applied %s with %d dispenses", passage.event_id, len(dispenses))
        if progress is not None:
            progress()
    log.info("simulated %d passages on line %s (%s)", len(order), line.id, lubricate)
    return Simulation(
        line, config_path, lubricate, trains, plans, model, records, summaries, results
    )


def _passage_summary(
    model: TwinModel,
    records: dict[RailKey, RailRecord],
    results: RunResults,
    result: PassageResult,
    index: int,
    k: int,
    before: dict[str, float],
    dispenses: list[Dispense],
) -> dict[str, Any]:
    """Record the passage and summarise it (zones, curves, mass balance)."""
    passage = result.passage
    track = passage.track
    rails: dict[str, Any] = {}
    for rail, rail_result in result.rails.items():
        record = records[(track, rail)]
        after = model.rail_mg(track, rail)
        record.record(k, rail_result, after)
        balance = rail_balance(rail_result, before[rail], float(after.sum()))
        cumulative = results.tracks[track].add_balance(balance)
        rails[rail] = {"passage": balance.to_dict(), "cumulative": cumulative.to_dict()}
    zone = model.line.config.traffic.zone
    return {
        "index": index,
        "track_index": k,
        "event_id": passage.event_id,
        "track": track,
        "consist": passage.consist,
        "direction": passage.direction,
        "entry_time": _iso(passage.entry_time_ns, zone),
        "exit_time": _iso(passage.exit_time_ns, zone),
        "lubricated": bool(dispenses),
        "dispensed_g": float(sum(d.mass_g for d in dispenses)),
        "zones": [z.to_dict() for z in zone_summaries(model, track, result)],
        "curves": [c.to_dict() for c in curve_summaries(model, track, result)],
        "rails": rails,
    }


def _iso(time_ns: int, zone: dt.tzinfo) -> str:
    return dt.datetime.fromtimestamp(time_ns / NS_PER_S, tz=zone).isoformat()


# ----- writing -------------------------------------------------------------------------


def _meta(sim: Simulation) -> dict[str, Any]:
    line = sim.line
    return {
        "line": {"id": line.id, "name": line.config.name, "config": str(sim.config_path)},
        "parameters": line.params.model_dump(mode="json"),
        "segment_length_m": line.dx_m,
        "scenario": sim.scenario,
        "trains": sim.trains,
        "passages": {
            track: [
                {"event_id": p.event_id, "entry_time_ns": p.entry_time_ns,
                 "exit_time_ns": p.exit_time_ns}
                for p in passages
            ]
            for track, passages in sim.plans.items()
        },
        "rails": {
            f"{track}.{rail}": {
                "flange_wheels": list(r.flange_wheels),
                "recorded_wheels": {"first": _first(r), "last": _last(r)},
            }
            for (track, rail), r in sim.records.items()
        },
        "units": {
            "q_max_j": "J", "chainage_m": "m", "dose_mg": "mg", "rail_deposit_mg": "mg",
            "rail_mg": "mg", "first_wheel_mu": "-", "first_wheel_mg": "mg",
            "last_wheel_mu": "-", "last_wheel_mg": "mg", "energy_j": "J", "dry_energy_j": "J",
            "consumed_mg": "mg", "wear_ug": "ug", "dry_wear_ug": "ug", "wheel_exit_mg": "mg",
        },
        "layout": "keys <track>.<rail>.<name>; rows passages of that track in order, columns "
        "segments in track chainage order; q_max_j rows are the train's guiding wheelsets "
        "front to back; doses as COO (dose_passage, dose_wheel, dose_segment, dose_mg)",
    }


def _first(record: RailRecord) -> int | None:
    return record.recorded_wheels[0] if record.recorded_wheels else None


def _last(record: RailRecord) -> int | None:
    return record.recorded_wheels[-1] if record.recorded_wheels else None


def write_result_npz(sim: Simulation, path: Path) -> Path:
    """``result.npz``: ``<track>.<rail>.<name>`` arrays and a ``meta`` JSON string."""
    arrays: dict[str, npt.NDArray[Any]] = {
        f"{track}.{rail}.{name}": array
        for (track, rail), record in sim.records.items()
        for name, array in record.arrays().items()
    }
    arrays["meta"] = np.array(json.dumps(_meta(sim)))
    np.savez_compressed(path, allow_pickle=False, **arrays)
    return path


def totals(sim: Simulation) -> dict[str, Any]:
    """Per track and rail after the run: lubricated length, lubricant, grease used."""
    model, line = sim.model, sim.line
    params = line.params.transport
    out: dict[str, Any] = {}
    for track in sim.plans:
        rails = {}
        for rail in RAILS:
            balance = sim.results.tracks[track].balance.get(rail)
            rails[rail] = {
                "lubricated_length_m": lubricated_length_m(
                    model.mu_field(track, rail), params, line.dx_m
                ),
                "on_rail_mg": float(model.rail_mg(track, rail).sum()),
                "balance": None if balance is None else balance.to_dict(),
            }
        lubs = [lub for lub in line.lubricators.values() if lub.track == track]
        out[track] = {
            "lubricated_length_m": sum(r["lubricated_length_m"] for r in rails.values()),
            "grease_used_g": sim.results.grease_of(lub.id for lub in lubs),
            "rails": rails,
            "lubricators": {
                lub.id: {
                    "dispensed_g": sim.results.grease_g[lub.id],
                    "reservoir_kg": model.reservoir_g[lub.id] / 1000.0,
                    "low_level": model.reservoir_g[lub.id] / 1000.0 < lub.reservoir.low_level_kg,
                }
                for lub in lubs
            },
        }
    return out


def write_summary_json(sim: Simulation, path: Path) -> Path:
    """``summary.json``: scenario, parameters, per-passage summaries and totals."""
    document = {
        "line": {"id": sim.line.id, "name": sim.line.config.name, "config": str(sim.config_path)},
        "scenario": sim.scenario,
        "parameters": sim.line.params.model_dump(mode="json"),
        "definitions": {
            "lubricated_length_m": "metres where the published mu (rail lubricant only) is "
            "below mu_mid = (mu_lub + mu_dry) / 2 (SPEC §1)",
            "zone": "from a lubricator to the next lubricator downstream on the same rail, "
            "or to the track end (SPEC §1)",
            "energy_saving_j": "dry_energy_j - energy_j (SPEC §4)",
            "wear_index_n_mm2": "sum of frictional energy over the curve's outer rail / sum "
            "of dx * contact area over its flange-contact wheel-segments (thesis eq. 22)",
            "balance": "initial_on_rail_mg + dosed_mg = on_rail_mg + left_on_wheels_mg + "
            "consumed_mg; residual_mg is the rounding error",
        },
        "passages": sim.passages,
        "totals": totals(sim),
    }
    path.write_text(json.dumps(document, indent=1, allow_nan=False), encoding="utf-8")
    return path


def detail_lubricator(sim: Simulation, track: str) -> tuple[str, str, float] | None:
    """(lubricator, rail, chainage m) of the detail figures: the first on the first rail."""
    for rail in RAILS:
        zones = sim.line.zones[(track, rail)]
        if zones:
            lub = sim.line.lubricators[zones[0].lubricator]
            return lub.id, rail, lub.chainage_m
    return None


def write_figures(sim: Simulation, out_dir: Path) -> list[Path]:
    """Seed 000's Figures 4-7 per track (``fig4_<track>.png`` ...); returns the files."""
    from services.tools import figures  # matplotlib only when figures are asked for

    greased = {(p["track"], p["track_index"]): p["lubricated"] for p in sim.passages}
    labels_by_track = {
        track: [
            f"train {k + 1}" + ("" if greased[(track, k)] else " (no grease)")
            for k in range(len(passages))
        ]
        for track, passages in sim.plans.items()
    }
    params = sim.line.params.transport
    written = []
    for track, labels in labels_by_track.items():
        left, right = sim.records[(track, "left")], sim.records[(track, "right")]
        written.append(
            figures.track_lubricant(
                out_dir / f"fig4_{track}.png", left.chainage_m,
                left.series["first_wheel_mg"], right.series["first_wheel_mg"], labels,
                f"{sim.line.id} {track}: lubricant on the first flange-contact wheel",
            )
        )
        found = detail_lubricator(sim, track)
        if found is None:
            log.info("track %s has no lubricator: no detail figures", track)
            continue
        lub_id, rail, chainage = found
        record = sim.records[(track, rail)]
        window = (max(0.0, chainage + DETAIL_WINDOW_M[0]),
                  min(sim.line.geometry[track].length_m, chainage + DETAIL_WINDOW_M[1]))
        stem = "fig7" if sim.lubricate == "first" else "fig5"
        where = f"{sim.line.id} {track}, {rail} rail, lubricator {lub_id} at {chainage:.0f} m"
        for suffix, wheel in (("a", "first"), ("b", "last")):
            written.append(
                figures.detail(
                    out_dir / f"{stem}{suffix}_{track}.png", record.chainage_m,
                    record.series[f"{wheel}_wheel_mg"], labels, window,
                    "lubricant on wheel (mg)", f"{where}: {wheel} flange-contact wheel",
                )
            )
        margin = 0.05 * (params.mu_dry - params.mu_lub)
        written.append(
            figures.detail(
                out_dir / f"fig6_{track}.png", record.chainage_m,
                record.series["first_wheel_mu"], labels, window,
                "friction coefficient mu (-)", f"{where}: mu met by the first wheel",
                ylim=(params.mu_lub - margin, params.mu_dry + margin),
            )
        )
    return written


# ----- the command ---------------------------------------------------------------------


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``simulate`` on the CLI."""
    parser = subparsers.add_parser(
        "simulate",
        help="run seed 000's scenarios on a line and write result.npz, summary.json, figures",
        description=(__doc__ or "").split("\n\n")[0],
    )
    parser.add_argument(
        "--config", required=True, metavar="LINE",
        help="line config: a file path or the name of a file in configs/lines/ (demo, seed000)",
    )
    parser.add_argument(
        "--trains", type=int, default=5, metavar="N", help="passages per track (default 5)",
    )
    parser.add_argument(
        "--lubricate", choices=SCENARIOS, default="all",
        help="lubricators active on all passages, or on the first of each track (default all)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, metavar="DIR",
        help="output folder (default out/<line id>-<scenario>)",
    )
    parser.add_argument(
        "--consist", default=None, metavar="ID",
        help="consist to run (default: the first of each track's traffic run)",
    )
    parser.add_argument("--no-figures", action="store_true", help="write no PNG figures")
    parser.set_defaults(handler=command)


def command(args: argparse.Namespace) -> int:
    """``lubtwin simulate``: run, write the outputs, print the report; returns the exit code."""
    try:
        config_path = resolve_line_path(args.config)
        line = LineModel(load_line(config_path))
    except ValueError as exc:  # ConfigError, or a config the line model refuses
        raise SimulationError(f"cannot use --config {args.config!r}: {exc}") from None
    out_dir: Path = (
        args.out if args.out is not None else Path("out") / f"{line.id}-{args.lubricate}"
    )
    total = args.trains * len(line.geometry)
    bar = _progress_bar(total)
    try:
        sim = run_simulation(
            line, config_path=config_path, trains=args.trains, lubricate=args.lubricate,
            consist=args.consist, progress=None if bar is None else (lambda: bar.update(1)),
        )
    finally:
        if bar is not None:
            bar.close()
    out_dir.mkdir(parents=True, exist_ok=True)
    files = [write_result_npz(sim, out_dir / "result.npz"),
             write_summary_json(sim, out_dir / "summary.json")]
    if not args.no_figures:
        files.extend(write_figures(sim, out_dir))
    print(report(sim, out_dir, files))
    return 0


def _progress_bar(total: int) -> Any:
    """Return a tqdm bar on stderr for long runs at a terminal, else None."""
    if total < PROGRESS_MIN_PASSAGES or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="passage", file=sys.stderr, desc="simulate")


def report(sim: Simulation, out_dir: Path, files: list[Path]) -> str:
    """Format the short report printed at the end of a run."""
    lines = [
        f"lubtwin simulate: line {sim.line.id}, --lubricate {sim.lubricate}, "
        f"{sim.trains} passage(s) per track",
        f"outputs in {out_dir}/: " + ", ".join(f.name for f in files),
    ]
    for track, figures in totals(sim).items():
        rails = ", ".join(
            f"{rail} {r['lubricated_length_m']:.0f} m" for rail, r in figures["rails"].items()
        )
        lines.append(
            f"  track {track}: lubricated {figures['lubricated_length_m']:.0f} m ({rails}); "
            f"grease used {figures['grease_used_g']:.1f} g"
        )
    if not any(sim.dispensed_g.values()):
        lines.append(
            "  note: no lubricator fired (a controller firing every N-th train fires on "
            "passage N; try more --trains or --lubricate all)"
        )
    return "\n".join(lines)

