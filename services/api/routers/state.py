"""The twin's current state: summaries, the last event, fields along a chainage range."""

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response

from schemas.api import CurveSummaryPublic, FieldPublic, LastEventPublic, ZoneSummaryPublic
from schemas.lubricator import RailSide
from schemas.summary import SummaryMessage
from services.api.deps import ServiceDep
from services.api.routers.common import errors
from services.api.service import ADHESION_SPREAD_QUANTITIES, SPREAD_QUANTITIES

router = APIRouter(prefix="/v1/lines/{line}/state", tags=["state"])

FIELD_HEADER = "X-Lubtwin-Field"
"""Header of a binary field response: its ``schemas.events.FieldMeta`` as JSON."""

Quantity = Literal[
    "mu", "lubricant_mg", "adhesion_mu", "mu_p10", "mu_p50", "mu_p90",
    "adhesion_mu_p10", "adhesion_mu_p50", "adhesion_mu_p90",
]
"""The fields of a rail: published gauge-face friction coefficient (-), grease on the gauge
face (mg/segment), top-of-rail friction coefficient (adhesion, -); with the assimilation
ensemble on, the members' p10/p50/p90 of the gauge-face mu (-), and with its members' top of
rail the same of the adhesion mu (-)."""
BINARY_DEFAULT: Quantity = "mu"
"""The quantity of a binary field answer that names none."""

TrackQuery = Annotated[
    str | None, Query(min_length=1, max_length=64, description="Only this track.")
]


@router.get(
    "", response_model=SummaryMessage, summary="Line state summary", responses=errors(404, 503)
)
def get_state(line: str, service: ServiceDep) -> SummaryMessage:
    """The line summary, as published on ``lubtwin/<line>/summary``.

    Per track: every curve over its outer rail and every lubricator zone (mu min/mean/max,
    lubricated length, lubricant, the newest passage's friction energy and saving, wear);
    lubricator health; counters; sequence number, watermark and the last applied event.
    """
    return service.state(line)


@router.get(
    "/last-event", response_model=LastEventPublic, summary="Last applied event",
    responses=errors(404, 503),
)
def get_last_event(line: str, service: ServiceDep) -> LastEventPublic:
    """The newest applied event's id, the sequence number and the watermark."""
    return service.last_event(line)


@router.get(
    "/curves", response_model=list[CurveSummaryPublic], summary="Per-curve summaries",
    responses=errors(404, 422, 503),
)
def get_curves(line: str, service: ServiceDep, track: TrackQuery = None) -> list[CurveSummaryPublic]:
    """Every curve over its outer rail (units in the field names: m, mg, J, µg, N/mm²)."""
    return service.curves(line, track)


@router.get(
    "/zones", response_model=list[ZoneSummaryPublic], summary="Per-lubricator zone summaries",
    responses=errors(404, 422, 503),
)
def get_zones(
    line: str,
    service: ServiceDep,
    track: TrackQuery = None,
    lubricator: Annotated[
        str | None, Query(min_length=1, max_length=64, description="Only this lubricator.")
    ] = None,
) -> list[ZoneSummaryPublic]:
    """Every lubricator's zone per rail: from it to the next lubricator downstream."""
    return service.zones(line, track, lubricator)


@router.get(
    "/fields/{track}/{rail}",
    response_model=FieldPublic,
    summary="Fields along a chainage range",
    responses={
        200: {
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
            "description": "JSON arrays; or with format=binary the float32 little-endian "
            f"values, described by the {FIELD_HEADER} header (JSON FieldMeta).",
        },
        **errors(404, 422, 503),
    },
)
def get_field(
    line: str,
    track: str,
    rail: RailSide,
    service: ServiceDep,
    start_m: Annotated[
        float | None, Query(ge=0.0, le=1_000_000.0, description="Range start (m).")
    ] = None,
    end_m: Annotated[
        float | None, Query(gt=0.0, le=1_000_000.0, description="Range end (m), exclusive.")
    ] = None,
    quantity: Annotated[
        Quantity | None,
        Query(
            description="Which field: `mu` (the published gauge-face friction coefficient, "
            "-), `lubricant_mg` (grease on the gauge face, mg per segment) or `adhesion_mu` "
            "(the top-of-rail friction coefficient: the adhesion a tread meets, -). This is "
            "the interface selector: `adhesion_mu` is the top of rail, the others the gauge "
            "face. `mu_p10`, `mu_p50`, `mu_p90`: with the assimilation ensemble on, its "
            "members' percentiles of the gauge-face mu (-; a 422 on a line without one). "
            "`adhesion_mu_p10`, `adhesion_mu_p50`, `adhesion_mu_p90`: the same of the "
            "top-of-rail mu (-; a 422 where the members carry no top of rail). "
            "Absent: JSON gives every field the line has, binary gives `mu` (one quantity per "
            "binary answer). Any other value is a 422 naming these.",
        ),
    ] = None,
    format: Annotated[  # noqa: A002 - the query parameter's public name
        Literal["json", "binary"], Query(description="JSON arrays, or raw float32 LE.")
    ] = "json",
) -> Response | FieldPublic:
    """A rail's gauge-face mu and lubricant and its top-of-rail mu over ``[start_m, end_m)``.

    mu is the published friction (what a clean flange meets), lubricant the grease on the
    gauge face (mg per segment), adhesion_mu the top-of-rail mu (what a tread meets in
    traction and braking); whole segments, in track chainage order. `format=binary` gives one
    quantity (`quantity`, default `mu`) as float32 little-endian values; an `adhesion_mu`
    answer's contact span is the whole range (the tread touches wherever a train runs).
    """
    meta, values, span = service.field(line, track, rail, start_m, end_m)
    if format == "json":
        if quantity in SPREAD_QUANTITIES or quantity in ADHESION_SPREAD_QUANTITIES:
            service.spread_values(meta, values, quantity)  # a 422 on a line without ensemble
        return service.field_json(meta, values, span, quantity)
    quantity = quantity or BINARY_DEFAULT
    if quantity in SPREAD_QUANTITIES or quantity in ADHESION_SPREAD_QUANTITIES:
        array = service.spread_values(meta, values, quantity)
    else:
        array = {"mu": values.mu, "lubricant_mg": values.lubricant_mg,
                 "adhesion_mu": values.adhesion_mu}[quantity]
    # a percentile of the spread goes as one float32 array, described as mu (its FieldMeta
    # on the bus, mu_spread, holds all three)
    update: dict[str, object] = {"quantity": (
        "mu" if quantity in SPREAD_QUANTITIES
        else "adhesion_mu" if quantity in ADHESION_SPREAD_QUANTITIES else quantity
    )}
    if update["quantity"] == "adhesion_mu":
        update["contact_spans"] = ((0, meta.count),) if meta.count else ()
    meta = meta.model_copy(update=update)
    return Response(
        content=array[span].astype("<f4").tobytes(),
        media_type="application/octet-stream",
        headers={FIELD_HEADER: meta.model_dump_json()},
    )
