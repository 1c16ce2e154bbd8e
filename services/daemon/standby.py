"""Hot standby: a follower daemon that mirrors a line's leader and takes over when it dies.

``lubtwin daemon --standby`` runs a :class:`Standby` inside a ``Daemon``. While it follows it
subscribes to the line's inputs (``events/*``, ``device/*/reported``) and to the leader's
``acks``, and publishes nothing, declares no queryable and holds no liveliness token.

**Order.** Zenoh gives no total order across publishers, and the handler's end state is
independent of arrival order only within its windows (an event beyond the reorder window is
applied late; ``seq`` and the roll-back bookkeeping follow arrival). So the follower does not
apply events as they arrive: it applies them in the *leader's* order, the ``seq`` of each
non-duplicate ``Ack`` (the handler adds exactly 1 per applied event). An event is applied once
both its payload (from the bus) and its ack have arrived, with the journal commit first, as
the leader does; after it the follower's ``seq`` must equal the ack's. Hence the follower's
state is the leader's, bit for bit, at every seq it has reached.

**Gaps.** An ack whose event never reaches the follower (a command: it comes to the leader
as a query; or an event lost on the follower's link), a seq mismatch, or a missing ack: after
``standby_gap_s`` (at once for a command) the follower loads the leader's exact state
(``state/snapshot``), saves it as a snapshot in its own journal and goes on from there.

**Take-over.** When the leader's token goes (its session closed or its link broke) and no
other holder answers a liveliness query, the follower applies every acked event it holds in
seq order (waiting up to ``standby_gap_s`` for payloads still in flight; acked events that
never came are logged as lost), then declares the leader's publishers, queryables and token,
sends again the acks of the newest events it applied (up to ``batch_max``: the old leader may
have acked one to this follower and died before the ack reached its sender), and queues the
events it holds that the leader never acked, in arrival order, for the usual worker: they are
journaled, applied and acked. Senders re-send what has no ack; copies are duplicates.
"""

import contextlib
import json
import logging
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh

from schemas.events import Ack
from services.bus.client import TwinClient
from services.core.inputs import InputError, event_identity, parse_event
from services.core.state_codec import StateError, restore_handler
from services.core.summaries import track_summary
from services.daemon.startup import handler_settings

if TYPE_CHECKING:
    from services.daemon.daemon import Daemon, LineRuntime, _Inbound

log = logging.getLogger(__name__)


HELD_MAX_BYTES = 64 * 1024 * 1024
"""Payload bytes a standby holds at most for acks still to come (oldest dropped first; an
ack for a dropped one is a gap, closed by the leader's state). An engineering bound: at the
leader's batch latency it holds a few hundred events."""


class StandbyError(RuntimeError):
    """A follower cannot start or follow as asked; the message says why."""


@dataclass(frozen=True)
class TakeOver:
    """What a take-over did (``Standby.took_over``, logged)."""

    lost_at_s: float
    """``time.monotonic()`` when the leader's token was seen to go."""
    leading_at_s: float
    """``time.monotonic()`` when this daemon's token, queryables and publishers were declared."""
    applied_acked: int
    """Events the old leader had acked, applied during the take-over."""
    lost_acked: tuple[str, ...]
    """Event ids the old leader acked that never reached this follower (logged as errors)."""
    queued_unacked: int
    """Events the old leader never acked, queued to be journaled, applied and acked now."""


@dataclass(frozen=True)
class _Acked:
    event_id: str
    kind: str


class Standby:
    """The follower role of a one-line ``Daemon`` (module docs)."""

    def __init__(self, daemon: "Daemon") -> None:
        if len(daemon.configs) != 1:
            raise StandbyError(
                f"--standby follows one line; {len(daemon.configs)} were given "
                "(run one standby daemon per line)"
            )
        self.daemon = daemon
        self.settings = daemon.settings
        self.name = daemon.configs[0].id
        self.leader: str | None = None  # the zid of the session followed
        self.took_over: TakeOver | None = None
        self.resyncs = 0  # times the leader's exact state was loaded
        self._leading = False
        self._cond = threading.Condition()
        self._acks: dict[int, _Acked] = {}  # non-duplicate acks ahead of the state, by seq
        self._held: OrderedDict[str, _Inbound] = OrderedDict()  # payloads by event id, arrival order
        self._held_bytes = 0
        # acks of the newest events applied: sent again at take-over (the old leader may have
        # reached this follower with an ack and died before it reached the sender)
        self._recent: deque[Ack] = deque(maxlen=self.settings.batch_max)
        self._stuck_since: float | None = None
        self._lost_at: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscribers: list[object] = []

    @property
    def following(self) -> bool:
        """True until the take-over."""
        return not self._leading

    @property
    def runtime(self) -> "LineRuntime":
        """The followed line."""
        return self.daemon.lines[self.name]

    # ----- start -------------------------------------------------------------------------
    def start(self) -> None:
        """Find the leader, load its exact state, then follow it (a thread)."""
        session = self.daemon.session
        assert session is not None
        keys = self.runtime.keys
        self._subscribers.append(session.declare_subscriber(keys.acks, self._on_ack))
        self._subscribers.append(
            session.liveliness().declare_subscriber(keys.daemons, self._on_token, history=True)
        )
        client = TwinClient(session, self.name, timeout_s=self.settings.liveliness_timeout_s)
        deadline = time.monotonic() + self.settings.standby_wait_s
        while True:
            holders = client.holders()
            if len(holders) == 1:
                break
            if len(holders) > 1:
                raise StandbyError(
                    f"line {self.name!r} has {len(holders)} token holders ({', '.join(holders)}): "
                    "a standby follows exactly one leader; stop all but one"
                )
            if time.monotonic() > deadline:
                raise StandbyError(
                    f"no daemon serves line {self.name!r} (no liveliness token "
                    f"{keys.daemons} within {self.settings.standby_wait_s:g} s): a standby "
                    "needs a leader to follow; start the leader first (without --standby)"
                )
            time.sleep(0.2)
        self.leader = holders[0]
        # a leader busy with other lines (a fleet daemon) or a crowded host may take longer
        # than one query's timeout to answer: ask again until the wait is over
        deadline = time.monotonic() + self.settings.standby_wait_s
        while True:
            try:
                self._resync()
                break
            except StandbyError as exc:
                if time.monotonic() > deadline:
                    raise
                log.warning("standby of line %s: %s; asking again", self.name, exc)
                time.sleep(0.5)
        self._thread = threading.Thread(target=self._run, name="lubtwin-standby", daemon=True)
        self._thread.start()
        log.info("hot standby of line %s: following the daemon of Zenoh session %s at seq %d",
                 self.name, self.leader, self.runtime.handler.seq)

    def stop(self) -> None:
        """Stop following (the daemon saves its state as usual)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=30.0)
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()  # type: ignore[attr-defined]
            except Exception:  # noqa: BLE001 - closing anyway
                log.debug("undeclare failed", exc_info=True)
        self._subscribers.clear()

    # ----- bus callbacks (they only record) ------------------------------------------------
    def take(self, item: "_Inbound") -> bool:
        """Hold an inbound message while following (True); False once leading (queue it)."""
        event_id: str | None = None
        if item.reason is None and item.kind != "invalid":
            with contextlib.suppress(InputError):  # else the leader refuses it: no ack names it
                event_id = event_identity(parse_event(item.kind, item.payload))[0]
        with self._cond:
            if self._leading:
                return False
            if event_id is None or event_id in self._held:
                return True
            if event_id in self.runtime.handler.seen_ids:
                return True  # a re-send of what is applied
            while self._held and (len(self._held) >= self.settings.queue_max
                                  or self._held_bytes + len(item.payload) > HELD_MAX_BYTES):
                # the oldest un-acked one goes; if the leader acks it later, that is a gap
                # and the leader's state is loaded
                self._held_bytes -= len(self._held.popitem(last=False)[1].payload)
            self._held[event_id] = item
            self._held_bytes += len(item.payload)
            self._cond.notify_all()
        return True

    def _release(self, event_id: str) -> "_Inbound":
        """Under ``_cond``: take a held event out."""
        item = self._held.pop(event_id)
        self._held_bytes -= len(item.payload)
        return item

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = json.loads(sample.payload.to_bytes())
            seq, event_id, kind = int(ack["seq"]), str(ack["event_id"]), str(ack["kind"])
        except (ValueError, KeyError, TypeError):
            log.warning("standby: unreadable ack on %s ignored", sample.key_expr)
            return
        if ack.get("duplicate"):
            return
        with self._cond:
            if not self._leading and len(self._acks) < self.settings.queue_max:
                self._acks[seq] = _Acked(event_id, kind)
                self._cond.notify_all()

    def _on_token(self, sample: zenoh.Sample) -> None:
        zid = self.runtime.keys.token_zid(str(sample.key_expr))
        with self._cond:
            if self._leading or zid is None or zid != self.leader:
                if (zid is not None and self.leader is not None and zid != self.leader
                        and sample.kind == zenoh.SampleKind.PUT):
                    log.warning("standby: another session %s holds a token of line %s", zid,
                                self.name)
                return
            if sample.kind == zenoh.SampleKind.DELETE and self._lost_at is None:
                self._lost_at = time.monotonic()
                log.warning("standby: the leader %s of line %s is gone", zid, self.name)
                self._cond.notify_all()

    # ----- following ---------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait(timeout=0.05)
                lost = self._lost_at is not None
            try:
                if lost:
                    if self._leader_still_there():
                        continue
                    self._take_over()
                    return
                self._apply_ready()
                if self._gap_expired():
                    self._resync()
            except Exception:  # noqa: BLE001 - the follower keeps following
                log.exception("standby of line %s: following failed; loading the leader's state",
                              self.name)
                time.sleep(0.5)
                try:
                    self._resync()
                except Exception:  # noqa: BLE001
                    log.exception("standby: loading the leader's state failed")

    def _ready(self) -> list[tuple[int, "_Inbound"]]:
        """Under ``_cond``: the acked events that follow the state, with their payloads."""
        out: list[tuple[int, _Inbound]] = []
        seq = self.runtime.handler.seq
        for old in [s for s in self._acks if s <= seq]:
            del self._acks[old]
        while (acked := self._acks.get(seq + 1)) is not None and acked.event_id in self._held:
            out.append((seq + 1, self._release(acked.event_id)))
            del self._acks[seq + 1]
            seq += 1
        return out

    def _apply_ready(self) -> int:
        with self._cond:
            ready = self._ready()
        if ready:
            self._apply(ready)
        with self._cond:  # the gap clock runs from the last progress
            if not self._acks:
                self._stuck_since = None
            elif ready or self._stuck_since is None:
                self._stuck_since = time.monotonic()
        return len(ready)

    def _gap_expired(self) -> bool:
        """Whether an ack has waited too long for its event (at once for a command)."""
        with self._cond:
            if not self._acks or self._stuck_since is None:
                return False
            head = self._acks.get(self.runtime.handler.seq + 1)
            if head is not None and head.kind == "command":
                return True  # commands reach only the leader (a query): never on the bus
            return time.monotonic() - self._stuck_since > self.settings.standby_gap_s

    def _apply(self, ready: list[tuple[int, "_Inbound"]]) -> None:
        """Journal (one commit) then apply events in the leader's order, as its worker does."""
        daemon, runtime = self.daemon, self.runtime
        with daemon._lock:
            positions = daemon.journal.append(
                [(item.line, item.kind, item.topic, item.payload) for _, item in ready]
            )
            changed: set[str] = set()
            for (seq, item), pos in zip(ready, positions, strict=True):
                outputs = runtime.handler.handle_raw(item.kind, item.payload, item.topic)  # type: ignore[arg-type]
                runtime.journal_pos = pos
                runtime.since_snapshot += 1
                changed.update(outputs.changed_tracks)
                self._recent.extend(outputs.acks)
                if runtime.handler.seq != seq:
                    raise StandbyError(
                        f"applying {item.topic} gave seq {runtime.handler.seq}, the leader's "
                        f"ack says {seq}: the states differ"
                    )
            for track in changed:
                runtime.track_summaries[track] = track_summary(runtime.handler, track)
            if runtime.since_snapshot >= self.settings.snapshot_every:
                daemon._snapshot(runtime)

    def _resync(self) -> None:
        """Load the leader's exact state and save it as a snapshot of this journal."""
        daemon, runtime = self.daemon, self.runtime
        assert daemon.session is not None
        client = TwinClient(daemon.session, self.name, timeout_s=max(5.0, self.settings.liveliness_timeout_s))
        found = client.snapshot()
        if found is None:
            raise StandbyError(f"the leader of line {self.name!r} did not answer state/snapshot")
        try:
            handler = restore_handler(
                runtime.line, found.data, handler_settings(self.settings),
                accept_old_model=self.settings.accept_old_model,
            )
        except StateError as exc:
            raise StandbyError(f"the leader's state of line {self.name!r}: {exc}") from None
        with daemon._lock:
            runtime.handler = handler
            for track in runtime.line.geometry:
                runtime.track_summaries[track] = track_summary(handler, track)
            # this journal restarts from the leader's state: it supersedes every entry so far
            runtime.journal_pos = daemon.journal.last_pos(self.name)
            daemon._snapshot(runtime, wait=True)  # stored before anything follows it
        with self._cond:
            for event_id in [e for e in self._held if e in handler.seen_ids]:
                self._release(event_id)
            self._stuck_since = None
        self.resyncs += 1
        log.info("standby of line %s: loaded the leader's state at seq %d", self.name, handler.seq)

    # ----- take-over ---------------------------------------------------------------------
    def _leader_still_there(self) -> bool:
        """After the token went: whether some session holds one now (then follow it)."""
        assert self.daemon.session is not None
        client = TwinClient(self.daemon.session, self.name)
        holders = client.holders(self.settings.liveliness_timeout_s)
        if not holders:
            return False
        log.warning("standby of line %s: token holders %s are there; following %s",
                    self.name, holders, holders[0])
        with self._cond:
            self.leader, self._lost_at = holders[0], None
        self._resync()
        return True

    def _take_over(self) -> None:
        assert self._lost_at is not None
        lost_at = self._lost_at
        applied = self._apply_ready()
        deadline = time.monotonic() + self.settings.standby_gap_s
        while True:  # acked payloads may still be in flight from the senders
            with self._cond:
                waiting = bool(self._acks)
            if not waiting or time.monotonic() > deadline:
                break
            with self._cond:
                self._cond.wait(timeout=0.02)
            applied += self._apply_ready()
        with self._cond:  # acked by the old leader, never received: lost (logged)
            lost = tuple(a.event_id for _, a in sorted(self._acks.items())
                         if a.event_id not in self._held)
            late = [self._release(a.event_id) for _, a in sorted(self._acks.items())
                    if a.event_id in self._held]
            self._acks.clear()
        if lost:
            log.error("standby of line %s: %d events the old leader acked never reached this "
                      "follower and are lost: %s", self.name, len(lost), ", ".join(lost[:20]))
        for subscriber in self._subscribers:  # the old leader's acks and tokens no longer count
            try:
                subscriber.undeclare()  # type: ignore[attr-defined]
            except Exception:  # noqa: BLE001
                log.debug("undeclare failed", exc_info=True)
        self._subscribers.clear()
        with self._cond:
            # from here the bus callbacks queue for the worker; what is held goes first
            self._leading = True
            unacked = late + list(self._held.values())
            self._held.clear()
            self._held_bytes = 0
            self.daemon._become_leader(self.runtime, unacked, list(self._recent))
        self.took_over = TakeOver(lost_at, time.monotonic(), applied, lost, len(unacked))
        log.warning(
            "standby of line %s took over %.2f s after the leader went: %d acked events "
            "applied, %d un-acked queued, %d lost", self.name,
            self.took_over.leading_at_s - lost_at, applied, len(unacked), len(lost),
        )
