"""Read-only views of a handler's state: the published summary (SPEC §3, §5)."""

from dataclasses import asdict
from typing import Any

from schemas.measurements import MAX_RESIDUALS_ANSWER, ResidualsState
from services.core.alarms import AlarmMonitor
from services.core.handler import TwinHandler
from services.core.parameter_report import parameter_report
from twin.summary import (
    curve_summaries,
    grease_balance,
    wheel_balance,
    zone_balances,
    zone_summaries,
)


def track_summary(handler: TwinHandler, track: str) -> dict[str, Any]:
    """Curves and lubricator zones of one track, with the newest passage's figures.

    Per curve over its outer rail: min/mean/max published mu (-), lubricated length (m),
    lubricant on the rail (mg), friction energy and the saving against dry of the newest
    passage (J), wear (µg) and its regime. Per zone: the same over the lubricator's zone.
    """
    result = handler.last_results.get(track)
    return {
        "curves": [c.model_dump() for c in curve_summaries(handler.model, track, result)],
        "zones": [z.model_dump() for z in zone_summaries(handler.model, track, result)],
        "last_passage": None if result is None else result.passage.event_id,
        "balances": [z.to_dict() for z in zone_balances(handler.model, track)],
        "tor_balances": [
            z.to_dict() for z in zone_balances(handler.model, track, interface="top_of_rail")
        ],
    }


def line_summary(
    handler: TwinHandler, tracks: dict[str, dict[str, Any]], alarms: AlarmMonitor | None = None
) -> dict[str, Any]:
    """The summary message of a line: tracks, lubricators, counters, grease balance.

    The balance is the line's at the watermark (``twin.summary.grease_balance``); with every
    track's zone balances (``track_summary``) the fleet's part adds up to it. With ``alarms``
    (the daemon's monitor) also the active alarms, ``alarms``.
    """
    summary = {
        "line": handler.line_id,
        "seq": handler.seq,
        "event_time_ns": handler.watermark_ns,
        "last_event_id": handler.last_event_id,
        "tracks": tracks,
        "lubricators": handler.lubricator_health(),
        "settings": handler.lubricator_settings(),
        "counters": asdict(handler.counters),
        "balance": grease_balance(handler.model, handler.watermark_ns).to_dict(),
        "wheel_balance": wheel_balance(handler.model, handler.watermark_ns).to_dict(),
        "tor_balance": grease_balance(
            handler.model, handler.watermark_ns, "top_of_rail"
        ).to_dict(),
        "tor_wheel_balance": wheel_balance(
            handler.model, handler.watermark_ns, "top_of_rail"
        ).to_dict(),
    }
    if alarms is not None:
        summary["alarms"] = [m.model_dump(mode="json") for m in alarms.state(handler).active]
    if len(handler.residuals):  # from the first field reading on (summaries before keep their form)
        summary["residuals"] = residuals_by_curve(handler)
    if handler.model.ensemble is not None:  # the members' parameter estimate (issue 13 item 4)
        summary["parameters"] = parameter_report(handler.model)
    return summary


def residuals_by_curve(handler: TwinHandler) -> dict[str, dict[str, dict[str, Any]]]:
    """The residual aggregates as JSON: track -> curve -> ``<interface>/<quantity>`` -> figures."""
    return {
        track: {
            curve: {name: figures.model_dump(mode="json") for name, figures in groups.items()}
            for curve, groups in curves.items()
        }
        for track, curves in handler.residuals.by_curve().items()
    }


def residuals_state(
    handler: TwinHandler, track: str | None = None, limit: int = MAX_RESIDUALS_ANSWER
) -> ResidualsState:
    """The newest residuals (of ``track``; at most ``limit``, newest first) and the aggregates."""
    count = max(0, min(limit, MAX_RESIDUALS_ANSWER))
    return ResidualsState(
        line=handler.line_id,
        seq=handler.seq,
        kept=len(handler.residuals),
        residuals=handler.residuals.newest(count, track),
        aggregates=handler.residuals.by_curve(),
        energy=sorted(
            (r for r in handler.energy.values() if track is None or r.track == track),
            key=lambda r: (r.time_ns, r.event_id), reverse=True,
        )[:count],
    )
