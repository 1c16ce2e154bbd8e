"""What a twin source is (``TwinSource``) and the views of the state it hands out."""

from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
import zenoh
from pydantic import SecretStr

from schemas.alarms import AlarmState
from schemas.events import LubricatorCommand
from schemas.lubricator import Lubricator
from schemas.measurements import ResidualsState
from services.core.handler import HandlerSettings, TwinHandler
from services.tools.whatif.runs import StateCopy
from twin.line_model import LineModel

FloatArray = npt.NDArray[np.floating[Any]]
Mode = Literal["in-process", "zenoh", "memory"]


@dataclass(frozen=True)
class LiveView:
    """What the API reads of a line's state besides fields; copied, never shared."""

    seq: int
    watermark_ns: int
    last_event_id: str | None
    counters: dict[str, int]
    settings: dict[str, Lubricator]
    health: dict[str, dict[str, object]]
    device: dict[str, dict[str, Any]]  # desired and reported settings per lubricator


@dataclass(frozen=True)
class RailField:
    """A rail's fields as the twin holds them, full length, track chainage order."""

    seq: int
    event_time_ns: int
    mu: FloatArray
    lubricant_mg: FloatArray
    adhesion_mu: FloatArray  # top-of-rail mu (-)
    mu_spread: FloatArray | None = None  # p10, p50, p90 of the ensemble's mu (3 x n); None: off
    adhesion_spread: FloatArray | None = None  # the same of its members' adhesion mu; None: off


def live_view(handler: TwinHandler) -> LiveView:
    """A copy of the handler's sequence number, watermark, counters, settings and health."""
    return LiveView(
        seq=handler.seq,
        watermark_ns=handler.watermark_ns,
        last_event_id=handler.last_event_id,
        counters=asdict(handler.counters),
        settings=dict(handler.model.settings),
        health=handler.lubricator_health(),
        device=handler.lubricator_settings(),
    )


def rail_field(handler: TwinHandler, track: str, rail: str) -> RailField:
    """A copy of a rail's current fields."""
    return RailField(
        seq=handler.seq,
        event_time_ns=handler.watermark_ns,
        mu=handler.model.mu_field(track, rail),
        lubricant_mg=np.array(handler.model.rail_mg(track, rail)),
        adhesion_mu=handler.model.adhesion_field(track, rail),
        mu_spread=None if handler.model.ensemble is None
        else handler.model.ensemble.spread(track, rail, handler.model.wet(track)),
        adhesion_spread=None if handler.model.ensemble is None
        else handler.model.ensemble.tor_spread(track, rail),
    )


def copy_state(handler: TwinHandler) -> StateCopy:
    """An exact snapshot of the handler's state, for a what-if."""
    return StateCopy(handler.seq, handler.watermark_ns, handler.snapshot())


class TwinSource(ABC):
    """Where the twin lives; every method may block and is called off the event loop."""

    mode: ClassVar[Mode]

    def __init__(self, line_ids: list[str]) -> None:
        self.line_ids = line_ids

    def open(self) -> None:  # noqa: B027 - most sources have nothing to open
        """Connect, start or warm up (blocking); called once before serving, idempotent."""

    def close(self) -> None:  # noqa: B027
        """Release what ``open`` took."""

    def bus(self) -> zenoh.Session | None:
        """The open Zenoh session the twin's outputs can be subscribed on (None: no bus)."""
        return None

    def event_metrics(self) -> list[str]:
        """Exposition lines of the daemon's per-event timings, where this source sees them."""
        return []

    @abstractmethod
    def readiness(self, line: str | None = None) -> str | None:
        """None when ready (JIT warmed up, state loaded or reachable), else why not.

        With ``line``, that line alone: one slow or lost daemon of a network must not make
        the API refuse the lines other daemons serve.
        """

    def fault(self) -> str | None:
        """A fault that keeps the twin from taking events (e.g. its disk is full), or None.

        Reported by ``/ready`` only: reads still answer from the state held.
        """
        return None

    @abstractmethod
    def line_model(self, line: str) -> LineModel:
        """The line's model (geometry, lubricators, traffic); only once ready."""

    @property
    @abstractmethod
    def command_key(self) -> SecretStr | None:
        """The configured key that authorises mutations (None: mutations disabled)."""

    @property
    @abstractmethod
    def handler_settings(self) -> HandlerSettings:
        """The event-time windows of the twin's handler, for what-if copies."""

    @abstractmethod
    def summary(self, line: str) -> dict[str, Any]:
        """The line summary (``schemas.summary.SummaryMessage``)."""

    @abstractmethod
    def alarms(self, line: str) -> AlarmState:
        """The active alarms (``schemas.alarms.AlarmState``)."""

    @abstractmethod
    def residuals(self, line: str, track: str | None, limit: int) -> ResidualsState:
        """The newest ``limit`` residuals (of ``track``) and every aggregate (``state/residuals``)."""

    @abstractmethod
    def view(self, line: str) -> LiveView:
        """Sequence number, watermark, counters, settings and health."""

    @abstractmethod
    def field(self, line: str, track: str, rail: str) -> RailField:
        """A rail's current fields."""

    @abstractmethod
    def state_copy(self, line: str) -> StateCopy:
        """An exact snapshot of the current state, for a what-if."""

    @abstractmethod
    def command(self, line: str, command: LubricatorCommand) -> dict[str, Any]:
        """Store and apply a command; ``{"accepted": True, "seq": n}`` or a reason."""
