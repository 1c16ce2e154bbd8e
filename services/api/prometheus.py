"""Prometheus-style metrics: the twin's event counters and latency histograms.

No client library: the text exposition format (version 0.0.4) is a few lines, and the
histograms here are thread-safe and fixed-bucket.
"""

import bisect
import math
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

LATENCY_BUCKETS_S = (
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
)
"""Upper bounds of the latency buckets (s)."""
LAG_BUCKETS_S = (
    0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0, 21600.0,
    86400.0,
)
"""Upper bounds of the ingest-lag buckets (s): from a live feed to a replayed day."""
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@dataclass
class _Series:
    counts: list[int]
    total: float = 0.0
    count: int = 0


@dataclass
class Histogram:
    """A labelled histogram of durations (s)."""

    name: str
    help: str
    label_names: tuple[str, ...]
    buckets: Sequence[float] = LATENCY_BUCKETS_S
    _series: dict[tuple[str, ...], _Series] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def observe(self, value_s: float, *labels: str) -> None:
        """Count one observation of ``value_s`` seconds under ``labels``."""
        index = bisect.bisect_left(self.buckets, value_s)
        with self._lock:
            series = self._series.get(labels)
            if series is None:
                series = self._series[labels] = _Series([0] * (len(self.buckets) + 1))
            series.counts[index] += 1
            series.total += value_s
            series.count += 1

    def render(self) -> list[str]:
        """Exposition lines."""
        lines = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} histogram"]
        with self._lock:
            items = sorted(self._series.items())
            for labels, series in items:
                base = _labels(zip(self.label_names, labels, strict=True))
                cumulative = 0
                for bound, count in zip((*self.buckets, math.inf), series.counts, strict=True):
                    cumulative += count
                    le = "+Inf" if math.isinf(bound) else repr(bound)
                    bucket = _join(base, 'le="' + le + '"')
                    lines.append(f"{self.name}_bucket{bucket} {cumulative}")
                lines.append(f"{self.name}_sum{_braces(base)} {series.total!r}")
                lines.append(f"{self.name}_count{_braces(base)} {series.count}")
        return lines


@dataclass
class Counter:
    """A labelled counter."""

    name: str
    help: str
    label_names: tuple[str, ...]
    _values: dict[tuple[str, ...], int] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def inc(self, *labels: str) -> None:
        """Add one under ``labels``."""
        with self._lock:
            self._values[labels] = self._values.get(labels, 0) + 1

    def render(self) -> list[str]:
        """Exposition lines."""
        lines = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} counter"]
        with self._lock:
            for labels, value in sorted(self._values.items()):
                names = _labels(zip(self.label_names, labels, strict=True))
                lines.append(f"{self.name}{_braces(names)} {value}")
        return lines


def sample_lines(
    name: str, help_text: str, kind: str, samples: Iterable[tuple[dict[str, str], float]]
) -> list[str]:
    """Exposition lines of a metric whose values are read, not accumulated here."""
    lines = [f"# HELP {name} {help_text}", f"# TYPE {name} {kind}"]
    for labels, value in samples:
        lines.append(f"{name}{_braces(_labels(labels.items()))} {_number(value)}")
    return lines


class ApiMetrics:
    """The API's own measurements."""

    def __init__(self) -> None:
        self.http = Histogram(
            "lubtwin_http_request_duration_seconds",
            "Time to answer an HTTP request (s).",
            ("method", "route", "status"),
        )
        self.whatif = Histogram(
            "lubtwin_whatif_duration_seconds",
            "Time to answer a what-if query, queueing included (s).",
            ("line", "outcome"),
        )
        self.whatif_requests = Counter(
            "lubtwin_whatif_requests_total", "What-if queries by outcome.", ("line", "outcome"),
        )


class EventMetrics:
    """The daemon's handling of each message, as its timing hook reports it (in-process only).

    Fed by ``Daemon.timing_observers`` (``observe`` takes a ``services.daemon.EventTiming``);
    a twin reached over Zenoh has no such hook here, so these series are absent then.
    """

    def __init__(self) -> None:
        self.handling = Histogram(
            "lubtwin_event_handling_seconds",
            "Arrival at the daemon to the message's outputs published (s).",
            ("line", "kind", "outcome"),
        )
        self.lag = Histogram(
            "lubtwin_event_ingest_lag_seconds",
            "Arrival at the daemon minus the event's own time (s; applied events).",
            ("line", "kind"),
            buckets=LAG_BUCKETS_S,
        )

    def observe(self, line: str, kind: str, outcome: str, handling_s: float, lag_s: float | None) -> None:
        """Count one handled message."""
        self.handling.observe(handling_s, line, kind, outcome)
        if lag_s is not None:
            self.lag.observe(lag_s, line, kind)

    def render(self) -> list[str]:
        """Exposition lines."""
        return self.handling.render() + self.lag.render()


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(pairs: Iterable[tuple[str, str]]) -> str:
    return ",".join(f'{k}="{_escape(v)}"' for k, v in pairs)


def _braces(labels: str) -> str:
    return f"{{{labels}}}" if labels else ""


def _join(labels: str, extra: str) -> str:
    return f"{{{labels},{extra}}}" if labels else f"{{{extra}}}"


def _number(value: float) -> str:
    if isinstance(value, int) or float(value).is_integer():
        return str(int(value))
    return repr(float(value))
