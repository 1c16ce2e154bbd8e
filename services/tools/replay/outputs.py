"""What an offline replay writes: ``state.npz``, ``snapshot.npz``, ``summary.json``, figures.

The summary document holds per-curve figures (``twin.results.curve_end``/``curve_run``), the
line totals of the day (``run_totals``), the lubricators and the handler's own summaries.
"""

import datetime as dt
import json
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from services.core.summaries import line_summary, residuals_by_curve, track_summary
from services.tools.replay.day import NS
from services.tools.replay.offline import DayRun
from twin.geometry import RAILS
from twin.results import (
    curve_end,
    curve_lubricators,
    curve_run,
    lubricator_interfaces,
    run_totals,
)
from twin.summary import (
    GreaseBalance,
    friction_span,
    grease_balance,
    lubricated_length_m,
    wheel_balance,
    zone_balances,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def curve_figures(run: DayRun) -> list[dict[str, Any]]:
    """Per curve over its outer rail: the state at the end of the day and the day's totals.

    End: min/mean/max published mu (-), lubricated length (m), lubricant on the rail (g), the
    top of rail's min and mean mu over the curve on both rails (-, ``CurveSummary``'s).
    Day: grease of the flange greasers standing in the curve and the top-of-rail units'
    product (``tor_grease_g``) (g), consumed (g), friction energy
    and the saving against dry (J), wear (µg), the mean T-gamma/A wear index (N/mm²) and
    its regime, and the lubricated length averaged over the track's passages (m); the top of
    rail's friction energy over the curve on both rails, dry and the saving (J, ``tor_``).
    """
    line, model = run.line, run.handler.model
    params, dx = line.params.transport, line.dx_m
    standing = curve_lubricators(line)
    rows = []
    for track in line.geometry:
        for curve in line.curves(track):
            rail = curve.outer_rail
            lubs = standing[(track, curve.id)]
            end = curve_end(curve, model.mu_field(track, rail), model.rail_mg(track, rail), params, dx)
            day = curve_run(run.results, track, curve, lubs, lubricator_interfaces(line))
            tor = [friction_span(model.adhesion_field(track, r), curve.first_segment,
                                 curve.end_segment, line.params.top_of_rail.mu_dry) for r in RAILS]
            rows.append({
                "curve": curve.id, "track": track, "outer_rail": rail,
                "radius_m": float(curve.radius_m), "start_m": float(curve.start_m),
                "end_m": float(curve.end_m), "lubricators": lubs,
                "end": {
                    "mu_min": end.mu_min, "mu_mean": end.mu_mean, "mu_max": end.mu_max,
                    "lubricated_length_m": end.lubricated_length_m, "on_rail_g": end.on_rail_g,
                    "over_lubrication_g": end.over_lubrication_g,
                    "tor_mu_min": min(s[0] for s in tor),
                    "tor_mu_mean": float(np.mean([s[1] for s in tor])),
                },
                "day": {
                    "passages": day.passages, "grease_g": day.grease_g,
                    "tor_grease_g": day.tor_grease_g,
                    "consumed_g": day.consumed_g, "energy_j": day.energy_j,
                    "dry_energy_j": day.dry_energy_j, "energy_saving_j": day.energy_saving_j,
                    "wear_ug": day.wear_ug, "wear_index_n_mm2": day.wear_index_n_mm2,
                    "wear_regime": day.wear_regime,
                    "tor_energy_j": day.tor_energy_j, "tor_dry_energy_j": day.tor_dry_energy_j,
                    "tor_energy_saving_j": day.tor_energy_saving_j,
                    "lubricated_length_mean_m": run.results.tracks[track].mean_length_m(curve.id),
                },
            })
    return rows


def day_totals(run: DayRun) -> dict[str, Any]:
    """Line totals of the day: grease (g), consumed (g), energy and saving (J), lubricated m.

    With field readings in the day, ``residuals``: their aggregates per track, curve and
    ``<interface>/<quantity>`` (``services.core.summaries.residuals_by_curve``).

    Per interface: ``grease_g``, ``shots``, ``on_rail_g``, ``balance``, ``zone_balances`` and
    ``wheel_balance`` are the gauge face's (flange greasers); the ``tor_`` ones the top of
    rail's (the top-of-rail units' product). Each balance closes to rounding.
    """
    line, model = run.line, run.handler.model
    totals = run_totals([run.results], lubricator_interfaces(line))
    tor_zones, tor_wheels = day_parts(run, TOR)
    return {
        "grease_g": totals.grease_g,
        "shots": totals.shots,
        "tor_grease_g": totals.tor_grease_g,
        "tor_shots": totals.tor_shots,
        "consumed_g": totals.consumed_g,
        "on_rail_g": model.total_on_rails_mg() / 1000.0,
        "tor_on_rail_g": model.total_tor_mg() / 1000.0,
        "energy_j": totals.energy_j, "dry_energy_j": totals.dry_energy_j,
        "energy_saving_j": totals.energy_saving_j,
        "tor_consumed_g": totals.tor_consumed_g,
        "tor_energy_j": totals.tor_energy_j, "tor_dry_energy_j": totals.tor_dry_energy_j,
        "tor_energy_saving_j": totals.tor_energy_saving_j,
        "lubricated_length_m": float(sum(
            lubricated_length_m(model.mu_field(*key), line.params.transport, line.dx_m)
            for key in line.rails
        )),
        "balance": day_balance(run).to_dict(),
        "zone_balances": day_parts(run)[0],
        "wheel_balance": day_parts(run)[1],
        "tor_balance": day_balance(run, TOR).to_dict(),
        "tor_zone_balances": tor_zones,
        "tor_wheel_balance": tor_wheels,
        # field readings' residuals per track, curve and interface/quantity (a day with some)
        **({"residuals": residuals_by_curve(run.handler)} if len(run.handler.residuals) else {}),
    }


TOR = "top_of_rail"


def day_parts(
    run: DayRun, interface: str = "gauge_face"
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The day's balance per zone and the wheels' part (g; they add up to ``day_balance``)."""
    model, at_ns = run.handler.model, run.handler.watermark_ns
    zones = zone_balances(model, interface=interface)
    wheels = wheel_balance(model, at_ns, interface)
    start = run.tor_start_parts if interface == TOR else run.start_parts
    if start is not None:
        start_zones, start_wheels = start
        zones = [z.since(s) for z, s in zip(zones, start_zones, strict=True)]
        wheels = wheels.since(start_wheels)
    return [z.to_dict() for z in zones], wheels.to_dict()


def day_balance(run: DayRun, interface: str = "gauge_face") -> GreaseBalance:
    """The grease balance of the replayed day: from the start state to the end (docs/model.md).

    Of the gauge face, or of the top of rail with ``interface="top_of_rail"``.
    """
    end = grease_balance(run.handler.model, run.handler.watermark_ns, interface)
    start = run.tor_start_balance if interface == TOR else run.start_balance
    return end if start is None else end.since(start)


def summary_document(run: DayRun, baseline: DayRun | None = None) -> dict[str, Any]:
    """``summary.json``: what was replayed, per-curve figures, lubricators, totals, counters.

    With ``baseline`` (the same day without the overrides) its curve figures and totals are
    given beside (``recorded``).
    """
    handler, line = run.handler, run.line
    zone = line.config.traffic.zone
    document: dict[str, Any] = {
        "file": str(run.path),
        "line": {"id": line.id, "name": line.config.name},
        "start_state": None if run.start_seq is None else {"seq": run.start_seq},
        "end_state": {"seq": handler.seq, "watermark_ns": handler.watermark_ns,
                      "watermark": _iso(handler.watermark_ns, zone)},
        "inputs": {"fed": run.fed, "by_kind": dict(run.inputs)},
        "event_time": {
            "first": None if run.first_event_ns is None else _iso(run.first_event_ns, zone),
            "last": None if run.last_event_ns is None else _iso(run.last_event_ns, zone),
            "span_s": run.span_s,
        },
        "elapsed_s": run.elapsed_s,
        "counters": dict(line_summary(handler, {})["counters"]),
        "override": None if not run.overrides else {
            "lubricators": {
                k: v.model_dump(mode="json", include={"controller", "enabled"})
                for k, v in sorted(run.overrides.items())
            },
            "recorded_dispenses_replaced": run.replaced_dispenses,
            "dispenses_generated": run.generated_dispenses,
            "commands_skipped": run.skipped_commands,
        },
        "totals": day_totals(run),
        "curves": curve_figures(run),
        "lubricators": {
            lub_id: {**health, "interface": lubricator_interfaces(line)[lub_id],
                     "grease_g": float(run.results.grease_g.get(lub_id, 0.0)),
                     "shots": int(run.results.shots.get(lub_id, 0))}
            for lub_id, health in handler.lubricator_health().items()
        },
        "tracks": {track: track_summary(handler, track) for track in line.geometry},
    }
    if baseline is not None:
        document["recorded"] = {"totals": day_totals(baseline), "curves": curve_figures(baseline)}
    return document


def write_state_npz(run: DayRun, path: Path) -> Path:
    """Write ``state.npz``: the end state's fields, and ``meta`` (JSON).

    ``<track>.<rail>.rail_mg`` (mg per segment) and ``<track>.<rail>.mu`` (-), float64 in
    track chainage order, and ``<track>.chainage_m`` (segment centres, m).
    """
    model, line = run.handler.model, run.line
    arrays: dict[str, npt.NDArray[Any]] = {}
    for track, geometry in line.geometry.items():
        arrays[f"{track}.chainage_m"] = geometry.centres_m
        for rail in RAILS:
            arrays[f"{track}.{rail}.rail_mg"] = np.array(model.rail_mg(track, rail))
            arrays[f"{track}.{rail}.mu"] = model.mu_field(track, rail)
    meta = {"line": line.id, "file": str(run.path), "seq": run.handler.seq,
            "watermark_ns": run.handler.watermark_ns, "segment_length_m": line.dx_m,
            "units": {"rail_mg": "mg per segment", "mu": "-", "chainage_m": "m"}}
    arrays["meta"] = np.array(json.dumps(meta))
    save_npz_fast(path, arrays)
    return path


STATE_NPZ_LEVEL = 1
"""zlib level of ``state.npz`` (``np.savez_compressed`` uses 6). Its arrays are mostly runs
(clean rail, the dry mu, chainage steps): level 1 writes them some times faster for a file a
little larger; the arrays read back are the same bits (the golden digests read arrays)."""


def save_npz_fast(path: Path, arrays: dict[str, npt.NDArray[Any]]) -> None:
    """``np.savez_compressed(path, **arrays)`` at zlib level ``STATE_NPZ_LEVEL``.

    An ``.npz`` that ``np.load`` reads as numpy's own: one ``<name>.npy`` member per array,
    zip64, deflated.
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=STATE_NPZ_LEVEL) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)


def write_offline_outputs(
    run: DayRun, out_dir: Path, *, baseline: DayRun | None = None, figures: bool = True,
    snapshot_bytes: bytes | None = None,
) -> list[Path]:
    """Write the outputs of an offline replay to ``out_dir``; the files written.

    ``state.npz`` (``write_state_npz``), ``snapshot.npz`` (the exact end state, for
    ``restore_handler`` or ``lubtwin traffic --state``; ``snapshot_bytes`` if the caller
    already took it, ``run.handler.snapshot()``), ``summary.json`` (``summary_document``)
    and the figures (``write_day_figures``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = [write_state_npz(run, out_dir / "state.npz")]
    snapshot = out_dir / "snapshot.npz"
    snapshot.write_bytes(run.handler.snapshot() if snapshot_bytes is None else snapshot_bytes)
    files.append(snapshot)
    summary = out_dir / "summary.json"
    summary.write_text(
        json.dumps(summary_document(run, baseline), indent=1, allow_nan=False), encoding="utf-8"
    )
    files.append(summary)
    if figures:
        files.extend(write_day_figures(run, out_dir, baseline))
    return files


def write_day_figures(run: DayRun, out_dir: Path, baseline: DayRun | None = None) -> list[Path]:
    """Write the figures of a replayed day (PNG), per track; the files.

    The published mu at the start and end of the day (``mu_<track>.png``), the rail
    lubricant at the end (``lubricant_<track>.png``) and each curve's lubricated length over
    the day (``day_<track>.png``; beside an override, the recorded dosing dashed).
    """
    from services.tools import figures  # matplotlib only when figures are asked for

    line, model = run.line, run.handler.model
    params = line.params.transport
    margin = 0.05 * (params.mu_dry - params.mu_lub)
    written = []
    for track, geometry in line.geometry.items():
        x = geometry.centres_m
        window = (0.0, geometry.length_m)
        rows = [run.start_mu[(track, r)] for r in RAILS] + [model.mu_field(track, r) for r in RAILS]
        labels = [f"{r} rail, start" for r in RAILS] + [f"{r} rail, end" for r in RAILS]
        written.append(figures.detail(
            out_dir / f"mu_{track}.png", x, np.stack(rows), labels, window,
            "published friction mu (-)", f"{line.id} {track}: friction at the start and end of the day",
            ylim=(params.mu_lub - margin, params.mu_dry + margin),
        ))
        written.append(figures.detail(
            out_dir / f"lubricant_{track}.png", x,
            np.stack([np.array(model.rail_mg(track, r)) for r in RAILS]),
            [f"{r} rail" for r in RAILS], window, "lubricant on rail (mg per segment)",
            f"{line.id} {track}: lubricant on the rails at the end of the day",
        ))
        written.append(_timeline_figure(run, track, out_dir / f"day_{track}.png", baseline))
    return written


def _timeline_figure(run: DayRun, track: str, path: Path, baseline: DayRun | None) -> Path:
    from services.tools import figures

    return figures.save(timeline_figure(run, track, baseline), path)


def timeline_figure(run: DayRun, track: str, baseline: DayRun | None = None) -> "Figure":
    """``day_<track>.png``: each lubricated curve's length over the day (local hours)."""
    from services.tools import figures

    zone = run.line.config.traffic.zone

    sources = [run] if baseline is None else [run, baseline]
    # the curves lubricated at some time of the day in either run, drawn for both
    greased = [c.id for c in run.line.curves(track)
               if any(length[c.id] > 0 for source in sources
                      for _, length in source.results.tracks[track].timeline)]

    def lengths(source: DayRun) -> tuple[list[float], dict[str, list[float]]]:
        timeline = source.results.tracks[track].timeline
        hours = [_local_hours(t, zone) for t, _ in timeline]
        return hours, {c: [length[c] for _, length in timeline] for c in greased}

    hours, series = lengths(run)
    recorded_hours, recorded = lengths(baseline) if baseline is not None else (None, None)
    return figures.timeline_figure(
        hours, series, f"{run.line.id} {track}: lubricated length of each curve over the day",
        recorded, recorded_hours,
    )


def _iso(time_ns: int, zone: dt.tzinfo) -> str:
    return dt.datetime.fromtimestamp(time_ns / NS, tz=zone).isoformat(timespec="milliseconds")


def _local_hours(time_ns: int, zone: dt.tzinfo) -> float:
    local = dt.datetime.fromtimestamp(time_ns / NS, tz=zone)
    return local.hour + local.minute / 60.0 + local.second / 3600.0

