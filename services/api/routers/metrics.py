"""Prometheus-style metrics."""

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from services.api.deps import ServiceDep
from services.api.prometheus import CONTENT_TYPE

router = APIRouter(tags=["service"])


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    summary="Prometheus metrics",
    responses={200: {"content": {CONTENT_TYPE: {}}, "description": "Text exposition 0.0.4."}},
)
def metrics(service: ServiceDep) -> PlainTextResponse:
    """Twin counters, lubricator and curve gauges per line; latency histograms.

    Events accepted, rejected and duplicate, passages applied, sequence number and watermark
    per line; per lubricator reservoir, health and shots against settings; per curve mu
    (min, mean); histograms of event handling latency and ingest lag (daemon in this
    process only), of HTTP requests and of what-ifs.
    """
    return PlainTextResponse(service.metrics_text(), media_type=CONTENT_TYPE)
