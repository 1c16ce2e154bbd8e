"""The twin daemon: events in over Zenoh, friction field out (SPEC §5).

One worker thread owns every line's handler. Zenoh callbacks only enqueue; the worker
takes messages in batches, validates them, stores the accepted ones in the journal (one
commit per batch), applies them through the one handler and publishes fields, acks, errors
and summaries. Queries read the state under the same lock.

Key expressions, for a line ``<line>`` (``lubtwin/<line>/...``; ``services.bus.keys``):

- in: ``events/passage``, ``events/dispense``, ``events/weather`` (JSON, ``schemas.events``),
  ``events/measurement`` (field readings, ``schemas.measurements``);
- out: ``friction/<track>/<rail>``, ``lubricant/<track>/<rail>``, ``adhesion/<track>/<rail>``
  (float32 LE + JSON attachment ``FieldMeta``), ``summary`` (JSON) — the newest of each
  cached for late joiners (``services.bus.latest``) —, ``alarms`` (``AlarmMessage``, raised
  or cleared; ``services.core.alarms``), ``errors`` (``ErrorReport``), ``acks`` (``Ack``),
  ``residuals`` (``Residual``: each new or re-computed residual of a field reading),
  ``energy`` (``EnergyAttributionReport``: each new or re-computed energy attribution);
- queryables: ``state/summary``, ``state/friction/<track>/<rail>``,
  ``state/lubricant/<track>/<rail>``, ``state/adhesion/<track>/<rail>``, ``state/alarms``
  (``AlarmState``), ``state/residuals`` (``ResidualsState``; parameters ``track``, ``limit``),
  ``state/snapshot`` (the exact state, ``.npz``);
  ``command/lubricator`` (a ``SignedCommand``: a ``LubricatorCommand`` with an HMAC under a
  key of the daemon's keyring, ``services.bus.auth``; the key never travels);
- devices: ``device/<lubricator>/settings`` out (``DesiredSettings``, after an accepted
  command), ``device/<lubricator>/reported`` in (``ReportedSettings``, an input like an event);
- liveliness token ``daemon/<zid>`` (its session's id) while the line is served; clients take
  answers only from that session (``services.bus.client``).

Role: a leader (the default) or, with ``settings.standby``, a hot standby follower
(``services.daemon.standby``): it takes the inputs but declares no outputs, queryables or token
until it takes over (``Daemon._become_leader``).
"""

import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import zenoh
import zenoh.ext

from schemas.alarms import AlarmMessage
from schemas.events import MAX_PAYLOAD_BYTES, Ack, DesiredSettings, LubricatorCommand, ReportedSettings
from schemas.line import LineConfig
from schemas.measurements import MAX_RESIDUALS_ANSWER
from services.bus.auth import CommandRefused, CommandVerifier, Keyring, redact_api_keys
from services.bus.client import DaemonPresence, TwinClient
from services.bus.codec import (
    ENCODING_FIELD,
    ENCODING_JSON,
    ENCODING_SNAPSHOT,
    ENCODING_TEXT,
    encode_adhesion_spread,
    encode_field,
    encode_message,
    encode_spread,
    json_bytes,
    snapshot_attachment,
)
from services.bus.keys import EVENT_KINDS, QUANTITIES, LineKeys
from services.bus.latest import latest_publisher
from services.bus.settings import DAEMON_MAX_MESSAGE_BYTES
from services.core.alarms import AlarmMonitor
from services.core.handler import TwinHandler
from services.core.inputs import (
    Event,
    InputError,
    InputKind,
    check_event_time,
    error_report,
    event_identity,
    parse_event,
)
from services.core.outputs import Outputs
from services.core.state_codec import capture_handler
from services.core.summaries import line_summary, residuals_state, track_summary
from services.daemon.journal import Journal, StorageFull
from services.daemon.retention import retain
from services.daemon.settings import STANDBY_MAX_MESSAGE_BYTES, DaemonSettings
from services.daemon.standby import Standby, StandbyError
from services.daemon.startup import StartError, load_line_state
from services.daemon.state_lock import StateLock
from services.daemon.warmup import warm_up, warm_up_daemon
from services.log.layout import event_time_of
from services.log.writer import McapDayLog
from twin.ensemble import with_members
from twin.line_model import LineModel

log = logging.getLogger(__name__)
T = TypeVar("T")
__all__ = ["Daemon", "DaemonError", "EventTiming", "LineRuntime", "residual_query", "warm_up"]
"""``warm_up`` is ``services.daemon.warmup``'s, imported from here by the API and replay."""


class DaemonError(RuntimeError):
    """The daemon cannot start as asked; the message says why."""


@dataclass
class _Inbound:
    line: str
    kind: InputKind | Literal["invalid"]
    topic: str
    payload: bytes
    reply: Future[dict[str, Any]] | None = None
    reason: str | None = None  # set for a message refused before parsing
    arrived_ns: int = field(default_factory=time.time_ns)  # wall clock at arrival (ns UTC)
    arrived_s: float = field(default_factory=time.perf_counter)  # for durations


@dataclass(frozen=True)
class EventTiming:
    """How long the daemon took with one message, for metrics (``Daemon.timing_observers``).

    ``handling_s``: arrival at the daemon to its outputs (fields, acks, errors) published.
    ``lag_s``: arrival minus the event's own time (its exit for a passage); None if refused.
    """

    line: str
    kind: str
    outcome: Literal["applied", "refused"]
    handling_s: float
    lag_s: float | None


@dataclass
class LineRuntime:
    """One served line: its handler and publishers."""

    name: str
    line: LineModel
    handler: TwinHandler
    publishers: dict[str, "zenoh.Publisher | zenoh.ext.AdvancedPublisher"] = field(default_factory=dict)
    track_summaries: dict[str, dict[str, Any]] = field(default_factory=dict)
    since_snapshot: int = 0
    journal_pos: int = 0
    log: McapDayLog | None = None
    alarms: AlarmMonitor | None = None
    snapshot_job: "Future[None] | None" = None
    """The snapshot being encoded and stored off the worker (``Daemon._snapshot``)."""

    @property
    def keys(self) -> LineKeys:
        """The line's key expressions."""
        return LineKeys(self.name)


class Daemon:
    """Serves one or more lines on one Zenoh session."""

    def __init__(
        self,
        settings: DaemonSettings,
        configs: list[LineConfig],
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        names = [c.id for c in configs]
        if len(set(names)) != len(names):
            raise DaemonError(f"line names {names} must be unique (use --as-line to rename)")
        self.settings = settings
        # the assimilation ensemble each line runs (the daemon's setting, twin.ensemble)
        configs = [with_members(c, settings.ensemble_members) for c in configs]
        self.configs = configs
        self.keyring = Keyring(
            settings.command_key, settings.command_key_id, settings.command_keyring
        )
        self.verifier = CommandVerifier(self.keyring, settings.command_window_s)
        self.clock = clock
        self.lines: dict[str, LineRuntime] = {}
        self.session: zenoh.Session | None = None
        # bounded: a flood waits briefly in the callbacks, then is dropped and counted
        self._queue: queue.Queue[_Inbound] = queue.Queue(maxsize=settings.queue_max)
        # per line: messages dropped in a callback because the queue stayed full (/metrics)
        self.inbound_dropped: dict[str, int] = {c.id: 0 for c in configs}
        self._dropped_lock = threading.Lock()
        self._max_future_ns = _ns(settings.max_future_skew_s)
        self._max_past_ns = _ns(settings.max_past_age_s)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        # snapshots are encoded and stored here, off the worker's passage path (_snapshot)
        self._snapshotter = ThreadPoolExecutor(1, thread_name_prefix="lubtwin-snapshot")
        self._declared: list[Any] = []
        self._owns_session = True
        # one owner per state directory, before the journal or any MCAP file is touched
        self._state_lock: StateLock | None = StateLock.acquire(settings.state_dir)
        try:
            self.journal = Journal(settings.state_dir / "journal.sqlite3")
        except BaseException:
            self._release_state_dir()
            raise
        self.ready = threading.Event()
        # storage faults by operation ("append", "save_snapshot"): set when a write could
        # not be committed, cleared by the next one that is; /ready reports them
        self._storage_faults: dict[str, str] = {}
        # called by the worker for every message handled (the API's /metrics registers here)
        self.timing_observers: list[Callable[[EventTiming], None]] = []
        # the role: None = leader; a Standby follows the line's leader until it takes over
        try:
            self.standby: Standby | None = Standby(self) if settings.standby else None
        except StandbyError as exc:
            self.journal.close()
            self._release_state_dir()
            raise DaemonError(str(exc)) from None

    @property
    def storage_fault(self) -> str | None:
        """Why the state directory cannot take writes now, or None (what ``/ready`` reports)."""
        faults = dict(self._storage_faults)
        return "; ".join(faults[k] for k in sorted(faults)) or None

    # ----- life cycle --------------------------------------------------------------------
    def start(self, session: zenoh.Session | None = None) -> None:
        """Open Zenoh, claim the lines, load state, warm up, subscribe; then ready.

        ``session``: a Zenoh session to serve on instead of opening one (several daemons of
        one process share it, ``services.daemon.multi``); its owner opens it timestamped
        and closes it after ``stop``.
        """
        self._owns_session = session is None
        # timestamped: the advanced publishers of the fields order their caches by it; a
        # standby takes the leader's whole state as one message
        largest = DAEMON_MAX_MESSAGE_BYTES if self.standby is None else STANDBY_MAX_MESSAGE_BYTES
        self.session = session if session is not None else zenoh.open(
            self.settings.zenoh.zenoh_config(timestamping=True, max_message_bytes=largest)
        )
        try:
            for config in self.configs:
                if self.standby is None:  # a standby follows the holder instead
                    self._claim(config.id)
            for config in self.configs:
                self.lines[config.id] = self._load_line(config)
            self._snapshotter.submit(lambda: None).result()  # its thread, before the first day file
            for runtime in self.lines.values():
                warm_up_daemon(runtime.line, day_log=self.settings.mcap_log)
                if self.standby is not None:
                    self._declare_inputs(runtime)
                    continue
                self._declare(runtime)
                self._serve(runtime)
            if self.standby is not None:
                try:
                    self.standby.start()
                except StandbyError as exc:
                    raise DaemonError(str(exc)) from None
            else:
                self._start_worker()
        except BaseException:
            if self.standby is not None:
                self.standby.stop()
            self._close_session()
            self.journal.close()
            self._release_state_dir()
            raise
        self.ready.set()
        log.info("lubtwin daemon ready: lines %s", sorted(self.lines))

    def _serve(self, runtime: LineRuntime) -> None:
        """What a leader does once declared: re-send desired settings, raise active alarms."""
        self._resend_desired(runtime)
        assert runtime.alarms is not None
        with self._lock:  # what the state it starts from has active, raised again
            self._publish_alarms(runtime, runtime.alarms.start(runtime.handler))

    def _start_worker(self) -> None:
        self._worker = threading.Thread(target=self._work, name="lubtwin-worker", daemon=True)
        self._worker.start()

    def _become_leader(
        self, runtime: LineRuntime, unacked: list[_Inbound], acked: list[Ack]
    ) -> None:
        """A standby's take-over: serve the line from the state it holds (its one role switch).

        Declares the publishers, queryables and token a leader has, sends ``acked`` again
        (acks of the newest events the old leader acked), starts the day log and the worker,
        then queues ``unacked`` (held events the old leader never acked, in arrival order)
        ahead of anything arriving now: they are journaled, applied, acked.
        """
        if self.settings.mcap_log:
            with self._lock:
                runtime.log = self._day_log(runtime.line.config, runtime.handler)
        self._declare_outputs(runtime)
        self._declare_serving(runtime)
        self._serve(runtime)
        with self._lock:
            self._publish(runtime, Outputs(acks=acked))
        self._start_worker()
        for item in unacked:
            self._queue.put(item)

    def stop(self) -> None:
        """Finish queued work, save every line's state, leave the network."""
        self._stop.set()
        if self.standby is not None:
            self.standby.stop()
        if self._worker is not None:
            self._worker.join(timeout=30.0)
        with self._lock:
            for runtime in self.lines.values():
                self._snapshot(runtime, wait=True)
                if runtime.log is not None:
                    runtime.log.close()
        self._snapshotter.shutdown(wait=True)
        self._close_session()
        self.journal.close()
        self._release_state_dir()
        log.info("lubtwin daemon stopped; state saved in %s", self.settings.state_dir)

    def release(self) -> None:
        """Close the journal and free the state directory of a daemon not running (idempotent).

        For a daemon made but never started, or whose start failed; ``stop`` does it for a
        running one.
        """
        self.journal.close()
        self._release_state_dir()

    def _release_state_dir(self) -> None:
        if self._state_lock is not None:
            self._state_lock.release()
            self._state_lock = None

    def _close_session(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        if self.session is not None and self._owns_session:
            self.session.close()  # type: ignore[no-untyped-call]
        self.session = None

    def _claim(self, name: str) -> None:
        """Refuse a line another session on the network holds a token of (split brain).

        The refusal names each holder's Zenoh session id and whether it answers the line's
        state queries (a token nobody answers behind is a rogue's or a hung process's).
        There is no take-over: this daemon cannot withdraw another session's token, and
        clients refuse a line two sessions claim, so a take-over would serve nobody.
        """
        assert self.session is not None
        wait_s = self.settings.liveliness_timeout_s
        client = TwinClient(self.session, name, timeout_s=wait_s)
        # a young session's query reaches only the peers it is linked to already; the tokens
        # of peers it links to during the wait come to a liveliness subscriber (a returning
        # old leader must see the standby that took over: README, Hot standby)
        presence = DaemonPresence(self.session, name)
        try:
            found = set(client.holders(wait_s))
            # the query answers at once (0.2 ms) with the peers linked so far: a peer still to
            # be linked (gossip through a hub, a router reached later) brings its token to the
            # subscriber only, so it is given the whole wait (a returning old leader started as
            # a leader beside the standby that took over, test_standby). A session that only
            # listens, scouting off, has no link to wait for: whoever joins it checks itself.
            zenoh_settings = self.settings.zenoh
            if not found and (zenoh_settings.connect or zenoh_settings.multicast_scouting
                              or zenoh_settings.config_file is not None):
                presence.present.wait(wait_s)
            zids = sorted(found | set(presence.holders))
        finally:
            presence.undeclare()
        if not zids:
            return
        held = "; ".join(
            f"{client.keys.daemon_token(z)} held by Zenoh session {z}, which "
            + ("answers the line's state queries: another daemon serves it"
               if client.answers_state(z, wait_s) else
               f"does not answer the line's state queries within {wait_s:g} s: a token with "
               "no daemon behind it (a rogue or a hung process)")
            for z in zids
        )
        raise DaemonError(
            f"line {name!r} is already served or claimed on this Zenoh network ({held}). Stop the "
            "process holding the token, start this one as its hot standby (--standby), or run "
            "this config under another name with "
            "--as-line; on a shared network use the secure profile (README, Security), whose "
            "access control lets only the line's daemon declare its token"
        )

    def _load_line(self, config: LineConfig) -> LineRuntime:
        cap_mb = self.settings.contact_cache_mb
        line = LineModel(config, contact_cache_bytes=None if cap_mb is None else int(cap_mb * 2**20))
        try:
            loaded = load_line_state(self.journal, self.settings, line)
        except StartError as exc:
            raise DaemonError(str(exc)) from None
        # the replayed tail counts towards the next snapshot: a daemon killed more often than
        # every snapshot_every events still snapshots, and the tail a restart replays stays short
        runtime = LineRuntime(config.id, line, loaded.handler, since_snapshot=loaded.replayed,
                              journal_pos=loaded.journal_pos)
        if self.settings.mcap_log and self.standby is None:  # a standby's starts at take-over
            # recovers unfinished files of an earlier crash; new files start from this state
            runtime.log = self._day_log(config, loaded.handler)
        for track in line.geometry:
            runtime.track_summaries[track] = track_summary(loaded.handler, track)
        runtime.alarms = AlarmMonitor(config.id, self.settings.alarm_thresholds(config.alarms))
        return runtime

    def _declare(self, runtime: LineRuntime) -> None:
        self._declare_outputs(runtime)
        self._declare_inputs(runtime)
        self._declare_serving(runtime)

    def _declare_outputs(self, runtime: LineRuntime) -> None:
        assert self.session is not None
        session, keys = self.session, runtime.keys
        block = zenoh.CongestionControl.BLOCK
        # the newest field of every rail and the summary are cached for late joiners
        # (services.bus.latest); acks and errors are for whoever listens now
        latest = [(keys.summary, ENCODING_JSON)]
        for track in runtime.line.geometry:
            for rail in ("left", "right"):
                latest += [
                    (keys.field(quantity, track, rail), ENCODING_FIELD) for quantity in QUANTITIES
                ]
                if runtime.line.params.ensemble.members > 0:  # the ensemble's spread of mu
                    latest.append((keys.spread(track, rail), ENCODING_FIELD))
                    if runtime.line.params.ensemble.tor_members:  # and of adhesion mu
                        latest.append((keys.adhesion_spread(track, rail), ENCODING_FIELD))
        publisher: zenoh.Publisher | zenoh.ext.AdvancedPublisher
        for key, encoding in latest:  # the publisher's encoding goes with each of its puts
            publisher = latest_publisher(session, key, encoding)
            runtime.publishers[key] = publisher
            self._declared.append(publisher)
        for key in (keys.errors, keys.acks, keys.alarms, keys.residuals, keys.energy):
            publisher = session.declare_publisher(
                key, encoding=ENCODING_JSON, congestion_control=block, express=True
            )
            runtime.publishers[key] = publisher
            self._declared.append(publisher)

    def _declare_inputs(self, runtime: LineRuntime) -> None:
        assert self.session is not None
        session, keys = self.session, runtime.keys
        # One subscriber for both event kinds: its callbacks run on one thread, in the order
        # the events arrived; two subscribers would let a burst of passages overtake the
        # dispenses sent before them.
        self._declared.append(
            session.declare_subscriber(keys.events, self._on_sample(runtime))
        )
        self._declared.append(
            session.declare_subscriber(keys.devices_reported, self._on_report(runtime))
        )

    def _declare_serving(self, runtime: LineRuntime) -> None:
        assert self.session is not None
        session, keys = self.session, runtime.keys
        self._declared.append(
            session.declare_queryable(keys.state, self._on_state_query(runtime))
        )
        self._declared.append(
            session.declare_queryable(keys.commands, self._on_command(runtime))
        )
        # the token names this session: clients take answers only from the session it names
        self._declared.append(
            session.liveliness().declare_token(keys.daemon_token(str(session.zid())))
        )

    # ----- inbound -----------------------------------------------------------------------
    def _enqueue(self, item: _Inbound) -> bool:
        """Queue a message from a bus callback: wait briefly for room, else drop it (counted).

        False if it was dropped. A standby that follows holds it instead (``Standby.take``).
        """
        if self.standby is not None and self.standby.take(item):
            return True
        try:
            self._queue.put(item, timeout=self.settings.queue_block_s)
        except queue.Full:
            with self._dropped_lock:  # callbacks of different subscribers run on different threads
                self.inbound_dropped[item.line] = self.inbound_dropped.get(item.line, 0) + 1
            log.error(
                "inbound queue full (%d messages) for %.1f s: dropped a message on %s",
                self.settings.queue_max, self.settings.queue_block_s, item.topic,
            )
            return False
        return True

    def _received(
        self, runtime: LineRuntime, kind: InputKind | None, key: str, sample: zenoh.Sample
    ) -> None:
        """Queue a sample (``kind`` None: not an event kind); an oversize one as its prefix."""
        size = len(sample.payload)
        if size > MAX_PAYLOAD_BYTES:
            # refused with the reason; only a prefix is copied, queued and logged
            prefix = sample.payload.to_bytes()[:OVERSIZE_PREFIX_BYTES]
            reason = (
                f"payload of {size} bytes is larger than the {MAX_PAYLOAD_BYTES} accepted; "
                f"dropped on arrival, its first {len(prefix)} bytes logged"
            )
            self._enqueue(_Inbound(runtime.name, "invalid", key, prefix, reason=reason))
            return
        payload = sample.payload.to_bytes()
        if kind is None:
            known = " or ".join(f"events/{k}" for k in EVENT_KINDS)
            reason = f"unknown event kind {runtime.keys.event_kind(key)!r} in {key}: expected {known}"
            self._enqueue(_Inbound(runtime.name, "invalid", key, payload, reason=reason))
            return
        self._enqueue(_Inbound(runtime.name, kind, key, payload))

    def _on_sample(self, runtime: LineRuntime) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            kind = runtime.keys.event_kind(key)
            known = kind if kind in EVENT_KINDS else None
            self._received(runtime, known, key, sample)  # type: ignore[arg-type]

        return callback

    def _on_report(self, runtime: LineRuntime) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            self._received(runtime, "report", str(sample.key_expr), sample)

        return callback

    def submit(self, line: str, kind: InputKind, payload: bytes, key: str = "") -> None:
        """Queue a message as if it had arrived on the bus (in-process drivers)."""
        self._queue.put(_Inbound(line, kind, key or LineKeys(line).event(kind), payload))

    def _on_command(self, runtime: LineRuntime) -> Callable[[zenoh.Query], None]:
        def callback(query: zenoh.Query) -> None:
            reply_key = runtime.keys.command_lubricator
            try:
                answer = self._command(runtime, query)
                query.reply(reply_key, json_bytes(answer), encoding=ENCODING_JSON)
            except Exception as exc:  # noqa: BLE001 - every failure goes back to the caller
                query.reply_err(
                    json_bytes({"accepted": False, "reason": str(exc)}), encoding=ENCODING_JSON
                )
            finally:
                query.drop()  # type: ignore[no-untyped-call]

        return callback

    def _command(self, runtime: LineRuntime, query: zenoh.Query) -> dict[str, Any]:
        payload = b"" if query.payload is None else query.payload.to_bytes()
        # what is reported and logged of a refused command: no key it may carry
        redacted = redact_api_keys(payload, withhold_unreadable=True)
        own = runtime.keys.command_lubricator
        if not zenoh.KeyExpr(str(query.key_expr)).intersects(zenoh.KeyExpr(own)):
            # answered, not stored: the reply could not go back on the key asked
            reason = f"command refused: sent to {query.key_expr}; commands go to {own}"
            self._queue.put(_Inbound(
                runtime.name, "command", str(query.key_expr), redacted, reason=reason
            ))
            raise CommandRefused(reason)
        try:
            text = self.verifier.verify(payload, runtime.name)
        except CommandRefused as exc:
            self._queue.put(_Inbound(
                runtime.name, "command", str(query.key_expr), redacted, reason=str(exc)
            ))
            return {"accepted": False, "reason": str(exc)}
        try:
            command = parse_event("command", text.encode())
        except InputError as exc:
            # reported and logged by the worker (it owns the log), without any key it carried;
            # an oversize body not at all (a prefix could hold the key)
            logged = b"" if len(payload) > MAX_PAYLOAD_BYTES else redacted
            self._enqueue(_Inbound(
                runtime.name, "command", str(query.key_expr), logged, reason=str(exc)
            ))
            return {"accepted": False, "reason": str(exc)}
        assert isinstance(command, LubricatorCommand)
        return self.submit_command(runtime.name, command, own)

    def submit_command(
        self, line: str, command: LubricatorCommand, key_expr: str = ""
    ) -> dict[str, Any]:
        """Authorise a command, store and apply it in order with the events; the answer.

        ``{"accepted": True, "seq": n}`` once stored and applied, else
        ``{"accepted": False, "reason": ...}``. Blocks until the worker has taken it.
        """
        runtime = self.lines.get(line)
        if runtime is None:
            return {"accepted": False, "reason": f"unknown line {line!r}"}
        if self.standby is not None and self.standby.following:
            return {"accepted": False, "reason": f"this daemon is a hot standby of line {line!r}: "
                    "send commands to the leader (the holder of the line's token)"}
        if not self.keyring:
            return {
                "accepted": False,
                "reason": "commands are disabled: the daemon has no command key configured",
            }
        stored = encode_message(command)
        future: Future[dict[str, Any]] = Future()
        item = _Inbound(line, "command", key_expr or runtime.keys.command_lubricator, stored, future)
        if not self._enqueue(item):
            return {
                "accepted": False,
                "reason": f"the daemon is overloaded (inbound queue of {self.settings.queue_max} "
                "messages full): send the command again later",
            }
        return future.result(timeout=30.0)

    def read(self, line: str, reader: Callable[[TwinHandler], T]) -> T:
        """Run ``reader`` on a line's handler under the state lock (a consistent view).

        ``reader`` must not keep references to mutable state: copy what it needs.
        """
        runtime = self.lines[line]
        with self._lock:
            return reader(runtime.handler)

    def _on_state_query(self, runtime: LineRuntime) -> Callable[[zenoh.Query], None]:
        def callback(query: zenoh.Query) -> None:
            try:
                asked = zenoh.KeyExpr(str(query.key_expr))
                with self._lock:
                    replies = self._state_replies(runtime, asked, str(query.parameters))
                    for key, payload, attachment, encoding in replies:
                        query.reply(key, payload, encoding=encoding, attachment=attachment)
            except Exception as exc:  # noqa: BLE001
                log.exception("state query failed")
                query.reply_err(str(exc).encode(), encoding=ENCODING_TEXT)
            finally:
                query.drop()  # type: ignore[no-untyped-call]

        return callback

    def _state_replies(
        self, runtime: LineRuntime, asked: zenoh.KeyExpr, parameters: str = ""
    ) -> list[tuple[str, bytes, bytes | None, zenoh.Encoding]]:
        name, handler, keys = runtime.name, runtime.handler, runtime.keys
        replies: list[tuple[str, bytes, bytes | None, zenoh.Encoding]] = []
        snapshot_key = keys.state_snapshot
        if str(asked) == snapshot_key:
            return [(
                snapshot_key, handler.snapshot(), snapshot_attachment(handler.seq),
                ENCODING_SNAPSHOT,
            )]
        summary_key = keys.state_summary
        if asked.intersects(zenoh.KeyExpr(summary_key)):
            replies.append(
                (summary_key,
                 json_bytes(line_summary(handler, runtime.track_summaries, runtime.alarms)), None,
                 ENCODING_JSON)
            )
        alarms_key = keys.state_alarms
        if runtime.alarms is not None and asked.intersects(zenoh.KeyExpr(alarms_key)):
            body = runtime.alarms.state(handler).model_dump_json().encode()
            replies.append((alarms_key, body, None, ENCODING_JSON))
        residuals_key = keys.state_residuals
        if asked.intersects(zenoh.KeyExpr(residuals_key)):
            track, limit = residual_query(parameters)
            body = residuals_state(handler, track, limit).model_dump_json().encode()
            replies.append((residuals_key, body, None, ENCODING_JSON))
        for track in runtime.line.geometry:
            for update in handler.current_fields(track):
                for quantity in QUANTITIES:
                    key = keys.state_field(quantity, track, update.rail)
                    if asked.intersects(zenoh.KeyExpr(key)):
                        payload, attachment = encode_field(
                            update, name, quantity, runtime.line.dx_m
                        )
                        replies.append((key, payload, attachment, ENCODING_FIELD))
                key = keys.state_spread(track, update.rail)
                if update.mu_spread is not None and asked.intersects(zenoh.KeyExpr(key)):
                    payload, attachment = encode_spread(update, name, runtime.line.dx_m)
                    replies.append((key, payload, attachment, ENCODING_FIELD))
                key = keys.state_adhesion_spread(track, update.rail)
                if update.adhesion_spread is not None and asked.intersects(zenoh.KeyExpr(key)):
                    payload, attachment = encode_adhesion_spread(update, name, runtime.line.dx_m)
                    replies.append((key, payload, attachment, ENCODING_FIELD))
        return replies

    # ----- the worker --------------------------------------------------------------------
    def _work(self) -> None:
        while not (self._stop.is_set() and self._queue.empty()):
            try:
                first = self._queue.get(timeout=0.05)
            except queue.Empty:
                self._flush_logs()
                self._collect_snapshots()
                continue
            batch = [first]
            while len(batch) < self.settings.batch_max:
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                with self._lock:
                    self._process(batch)
                self._flush_logs()
            except Exception:  # noqa: BLE001 - the twin keeps running
                log.exception("processing a batch of %d messages failed", len(batch))
                for item in batch:
                    if item.reply is not None and not item.reply.done():
                        item.reply.set_result({"accepted": False, "reason": "internal error"})

    def _process(self, batch: list[_Inbound]) -> None:
        # 1. validate: each message is refused (outputs and reason) or accepted (its event);
        # a second copy of an event accepted earlier in this batch is not stored again: it is
        # answered as a duplicate where it arrived, once the first copy is applied
        verdicts: list[tuple[_Inbound, LineRuntime, Event | None, Outputs | None, str]] = []
        in_batch: set[tuple[str, str]] = set()  # (line, event id) accepted in this batch
        again: list[tuple[_Inbound, LineRuntime, Event]] = []
        for item in batch:
            runtime = self.lines[item.line]
            parsed_id: str | None = None
            try:
                if item.reason is not None or item.kind == "invalid":
                    raise InputError(item.reason or "invalid message")
                parsed = parse_event(item.kind, item.payload)
                parsed_id = event_identity(parsed)[0]
                if isinstance(parsed, ReportedSettings):
                    _check_report_key(runtime.keys, item.topic, parsed)
                # before the journal: a time far from the clock would poison the watermark
                check_event_time(
                    event_time_of(parsed), item.arrived_ns, self._max_future_ns, self._max_past_ns
                )
            except InputError as exc:
                refusal = runtime.handler.reject(item.topic, str(exc), item.payload, parsed_id)
                verdicts.append((item, runtime, None, refusal, str(exc)))
                continue
            identity = (item.line, event_identity(parsed)[0])
            if identity in in_batch:
                again.append((item, runtime, parsed))
                verdicts.append((item, runtime, None, None, "duplicate"))
                continue
            refused = runtime.handler.admit(parsed, topic=item.topic, payload=item.payload)
            if refused is not None:
                reason = refused.errors[0].reason if refused.errors else "duplicate"
                verdicts.append((item, runtime, None, refused, reason))
            else:
                in_batch.add(identity)
                verdicts.append((item, runtime, parsed, None, ""))
        # 2. store the accepted ones durably (one commit) before applying or acking any
        accepted = [v for v in verdicts if v[2] is not None]
        if accepted:
            self._fault("kill-before-commit")
        try:
            positions = iter(self.journal.append(
                [(item.line, item.kind, item.topic, item.payload) for item, *_ in accepted]
            ))
        except StorageFull as exc:
            # nothing of the batch is stored: nothing of it is applied or acked; each sender
            # hears why and sends again (the refused ones are answered as usual below)
            self._not_stored(accepted, str(exc))
            verdicts = [v for v in verdicts if v[2] is None]
            positions = iter(())
        else:
            if accepted:
                self._fault("kill-after-commit")
                self._storage_recovered("append")
        # 3. log, apply and publish in arrival order
        changed: set[tuple[str, str]] = set()
        settled: set[str] = set()  # lines whose desired or reported settings changed
        copies = iter(again)
        for item, runtime, event, refused, reason in verdicts:
            if event is None and refused is None:  # a copy of an event earlier in this batch
                _, runtime, copy = next(copies)
                refused = runtime.handler.admit(copy, topic=item.topic, payload=item.payload)
                if refused is None:  # its first copy failed to apply, so it was never seen
                    why = "a copy of an event that failed earlier in the same batch"
                    refused = runtime.handler.reject(item.topic, why, item.payload)
                    reason = why
            if event is None:
                assert refused is not None
                self._log_input(runtime, item, None)
                self._publish(runtime, refused)
                self._timed(item, "refused", None)
                self._answer(item, {"accepted": False, "reason": reason})
                continue
            pos = next(positions)
            # logged before it is applied: a new day's file starts from the state it meets
            self._log_input(runtime, item, event_time_of(event))
            try:
                outputs = runtime.handler.handle(event, topic=item.topic, payload=item.payload)
            except Exception as exc:  # noqa: BLE001 - a bug must not stop the other events
                log.exception("applying %s failed", item.topic)
                why = f"internal error applying this event: {exc!r}"
                self._publish_errors(runtime, [error_report(item.line, item.topic, why, item.payload)])
                self._answer(item, {"accepted": False, "reason": why})
                continue
            runtime.journal_pos = pos
            runtime.since_snapshot += 1
            self._publish(runtime, outputs)
            self._timed(item, "applied", event_time_of(event))
            changed.update((runtime.name, track) for track in outputs.changed_tracks)
            if item.kind in ("command", "report") or outputs.residuals or outputs.energy:
                settled.add(runtime.name)
            self._answer(item, {"accepted": outputs.accepted, "seq": runtime.handler.seq})
        # one summary per batch and line: under a burst it describes the newest state
        for name, track in changed:
            runtime = self.lines[name]
            runtime.track_summaries[track] = track_summary(runtime.handler, track)
        # the ensemble's spread once per batch, after the fields: the members' work waits
        # until here (twin.ensemble.Ensemble.flush), off the passage -> field latency
        for name, track in sorted(changed):
            self._publish_spread(self.lines[name], track)
        for name in {name for name, _ in changed}:
            runtime = self.lines[name]
            if runtime.alarms is not None:
                tracks = [track for line_name, track in changed if line_name == name]
                self._publish_alarms(runtime, runtime.alarms.evaluate(runtime.handler, tracks))
        for name in {name for name, _ in changed} | settled:
            runtime = self.lines[name]
            summary = json_bytes(
                line_summary(runtime.handler, runtime.track_summaries, runtime.alarms)
            )
            runtime.publishers[runtime.keys.summary].put(summary)
            if runtime.log is not None:
                runtime.log.log_output(runtime.keys.summary, summary)
            if runtime.since_snapshot >= self.settings.snapshot_every:
                self._snapshot(runtime)
        for runtime in self.lines.values():
            self._collect_snapshot(runtime)

    def _not_stored(
        self, accepted: list[tuple[_Inbound, LineRuntime, Event | None, Outputs | None, str]],
        why: str,
    ) -> None:
        if "append" not in self._storage_faults:
            log.error("storage fault: %s", why)
        self._storage_faults["append"] = f"events cannot be stored: {why}"
        reason = (
            f"not stored, not applied: {why}. The state directory needs space (or repair); "
            "send the event again once it has"
        )
        for item, runtime, event, _, _ in accepted:
            assert event is not None
            event_id, _ = event_identity(event)
            self._publish_errors(
                runtime, [error_report(item.line, item.topic, reason, item.payload, event_id)]
            )
            self._answer(item, {"accepted": False, "reason": reason})

    def _storage_recovered(self, operation: str) -> None:
        if self._storage_faults.pop(operation, None) is not None:
            log.warning("storage fault cleared: %s succeeded again", operation)

    def _timed(
        self, item: _Inbound, outcome: Literal["applied", "refused"], event_time_ns: int | None
    ) -> None:
        if not self.timing_observers:
            return
        lag = None if event_time_ns is None else (item.arrived_ns - event_time_ns) / 1e9
        timing = EventTiming(
            item.line, item.kind, outcome, time.perf_counter() - item.arrived_s, lag
        )
        for observer in self.timing_observers:
            try:
                observer(timing)
            except Exception:  # noqa: BLE001 - metrics must not stop the twin
                log.exception("a timing observer failed")

    def _answer(self, item: _Inbound, answer: dict[str, Any]) -> None:
        if item.reply is not None and not item.reply.done():
            item.reply.set_result(answer)

    def _publish(self, runtime: LineRuntime, outputs: Outputs) -> None:
        name, keys = runtime.name, runtime.keys
        for update in outputs.fields:
            for quantity in QUANTITIES:
                payload, attachment = encode_field(update, name, quantity, runtime.line.dx_m)
                key = keys.field(quantity, update.track, update.rail)
                runtime.publishers[key].put(payload, attachment=attachment)
                if runtime.log is not None:
                    runtime.log.log_output(key, payload, attachment, update.event_time_ns)
        for ack in outputs.acks:
            body = encode_message(ack)
            runtime.publishers[keys.acks].put(body)
            if runtime.log is not None:
                runtime.log.log_output(keys.acks, body)
        for residual in outputs.residuals:  # its reading's event time, like a field's
            body = residual.model_dump_json().encode()
            runtime.publishers[keys.residuals].put(body)
            if runtime.log is not None:
                runtime.log.log_output(keys.residuals, body, None, residual.time_ns)
        for report in outputs.energy:
            body = report.model_dump_json().encode()
            runtime.publishers[keys.energy].put(body)
            if runtime.log is not None:
                runtime.log.log_output(keys.energy, body, None, report.time_ns)
        self._publish_errors(runtime, outputs.errors)
        for desired in outputs.desired:
            self._send_desired(runtime, desired)

    def _publish_spread(self, runtime: LineRuntime, track: str) -> None:
        """Publish and log a track's ensemble spread of mu (``friction_spread``), if it runs one."""
        if runtime.handler.model.ensemble is None or runtime.line.params.ensemble.members == 0:
            return
        for update in runtime.handler.current_fields(track):
            samples = [(runtime.keys.spread(update.track, update.rail),
                        encode_spread(update, runtime.name, runtime.line.dx_m))]
            if update.adhesion_spread is not None:  # the members' top of rail (adhesion_spread)
                samples.append((runtime.keys.adhesion_spread(update.track, update.rail),
                                encode_adhesion_spread(update, runtime.name, runtime.line.dx_m)))
            for key, (payload, attachment) in samples:
                runtime.publishers[key].put(payload, attachment=attachment)
                if runtime.log is not None:
                    runtime.log.log_output(key, payload, attachment, update.event_time_ns)

    def _publish_alarms(self, runtime: LineRuntime, alarms: list[AlarmMessage]) -> None:
        """Publish and log alarms raised or cleared (``services.core.alarms``)."""
        for alarm in alarms:
            body = alarm.model_dump_json().encode()
            runtime.publishers[runtime.keys.alarms].put(body)
            if runtime.log is not None:
                runtime.log.log_output(runtime.keys.alarms, body, None, alarm.event_time_ns)
            log.info("alarm %s %s: mu %.3f against %.3f (seq %d)", alarm.alarm_id, alarm.state,
                     alarm.mu, alarm.threshold_mu, alarm.seq)

    def _resend_desired(self, runtime: LineRuntime) -> None:
        """Send every desired setting still unreported again, at start.

        A unit's report may have been lost while no daemon listened (a crash or a stop), or
        its gateway missed the setting.
        """
        for desired in runtime.handler.device.pending_messages():
            self._send_desired(runtime, desired)

    def _send_desired(self, runtime: LineRuntime, desired: DesiredSettings) -> None:
        """Send a desired setting to its unit (southbound), after the command is stored."""
        assert self.session is not None
        key, body = runtime.keys.device_settings(desired.lubricator), encode_message(desired)
        self.session.put(
            key, body, encoding=ENCODING_JSON, congestion_control=zenoh.CongestionControl.BLOCK
        )
        if runtime.log is not None:
            runtime.log.log_output(key, body, None, desired.time_ns)

    def _publish_errors(self, runtime: LineRuntime, errors: list[Any]) -> None:
        for report in errors:
            runtime.publishers[runtime.keys.errors].put(encode_message(report))
            if runtime.log is not None:
                runtime.log.log_error(report)

    def _log_input(self, runtime: LineRuntime, item: _Inbound, event_time_ns: int | None) -> None:
        if runtime.log is not None:
            runtime.log.log_input(item.kind, item.topic, item.payload, event_time_ns)

    def _flush_logs(self) -> None:
        for runtime in self.lines.values():
            if runtime.log is not None:
                runtime.log.maybe_flush()

    def _fault(self, point: str) -> None:
        """Test hook: SIGKILL this process at ``point`` if ``settings.fault`` names it.

        Off unless ``LUBTWIN_FAULT`` is set; the crash tests use it to kill the worker exactly
        before or after a batch's journal commit. It waits a moment first, so anything the
        worker already published (a premature ack) leaves the process and can be seen.
        """
        if self.settings.fault == point:
            log.warning("fault injection: SIGKILL at %s", point)
            time.sleep(0.3)
            os.kill(os.getpid(), signal.SIGKILL)

    def _snapshot(self, runtime: LineRuntime, *, wait: bool = False) -> None:
        """Snapshot the line: its state taken now, encoded and stored on the snapshot thread.

        The worker only takes the state (``capture_handler``: a copy of the model, references
        to the pre-states, which never change); encoding and the write of its file (tens of
        MB with the ensemble on; ``services.daemon.journal``: the journal's lock is held only
        for the small row that points to it) run off the passage path. The snapshot claims the journal
        position of the last event applied, which is committed already (events are journaled
        before they are applied), so a crash mid-write leaves the older snapshots and the
        whole journal. One snapshot per line at a time: while one is being written the next
        waits for a later batch. ``wait``: until this one is stored (``stop``).
        """
        self._collect_snapshot(runtime, wait=wait)
        if runtime.snapshot_job is not None:
            return
        started = time.perf_counter()
        captured = capture_handler(runtime.handler)
        captured_s = time.perf_counter() - started
        name, pos, keep = runtime.name, runtime.journal_pos, self.settings.snapshots_keep

        def store() -> None:  # on the snapshot thread: encoded straight into its file
            begun = time.perf_counter()
            size = self.journal.save_snapshot(name, pos, captured.write_to, keep=keep)
            # the timing a reader of benchmarks/daemon.py lines up with the slow passages
            log.info("snapshot of line %s at position %d stored: %.1f MB, written in %.0f ms "
                     "(captured in %.1f ms on the worker)", name, pos, size / 1e6,
                     (time.perf_counter() - begun) * 1e3, captured_s * 1e3)

        runtime.snapshot_job = self._snapshotter.submit(store)
        runtime.since_snapshot = 0
        if wait:
            self._collect_snapshot(runtime, wait=True)

    def _day_log(self, config: LineConfig, handler: TwinHandler) -> McapDayLog:
        """A line's day log; a new day's file starts on the snapshot thread (its start state)."""
        return McapDayLog(
            self.settings.mcap_dir, config, handler,
            capture=lambda: capture_handler(handler).to_bytes, executor=self._snapshotter,
        )

    def _collect_snapshots(self) -> None:
        """Finish every line's stored snapshot (retention, storage faults): the idle worker."""
        if any(r.snapshot_job is not None and r.snapshot_job.done() for r in self.lines.values()):
            with self._lock:
                for runtime in self.lines.values():
                    self._collect_snapshot(runtime)

    def _collect_snapshot(self, runtime: LineRuntime, *, wait: bool = False) -> None:
        """Once the line's snapshot is stored (or failed), what follows it, on the worker.

        Stored: retention (journal compaction, day logs). Not stored: the storage fault is
        reported, and the next batch tries again; the journal holds every event meanwhile.
        """
        job = runtime.snapshot_job
        if job is None or not (wait or job.done()):
            return
        runtime.snapshot_job = None
        try:
            job.result()
        except StorageFull as exc:
            # the journal still holds every event: no loss, a longer replay; tried again at
            # the next batch
            runtime.since_snapshot = max(runtime.since_snapshot, self.settings.snapshot_every)
            if "save_snapshot" not in self._storage_faults:
                log.error("storage fault: snapshot of line %s: %s", runtime.name, exc)
                self._publish_errors(runtime, [error_report(
                    runtime.name, runtime.keys.state_snapshot,
                    f"snapshot not saved: {exc}; the journal keeps every event", b"",
                )])
            self._storage_faults["save_snapshot"] = f"snapshots cannot be saved: {exc}"
            return
        except Exception:  # noqa: BLE001 - a failed snapshot must not stop the twin
            runtime.since_snapshot = max(runtime.since_snapshot, self.settings.snapshot_every)
            log.exception("snapshot of line %s failed; tried again at the next batch", runtime.name)
            return
        self._storage_recovered("save_snapshot")
        self._retain(runtime)

    def _retain(self, runtime: LineRuntime) -> None:
        """Retention at snapshot time: compact the journal, prune the day logs (settings)."""
        try:
            retain(self.journal, self.settings, runtime.name,
                   None if runtime.log is None else runtime.log.path)
        except Exception:  # noqa: BLE001 - retention failing must not stop the twin
            log.exception("retention of line %s failed; it is tried again at the next snapshot",
                          runtime.name)


OVERSIZE_PREFIX_BYTES = 256
"""How much of an oversize payload is kept, to log with its refusal (bytes)."""


def residual_query(parameters: str) -> tuple[str | None, int]:
    """(track, limit) of a ``state/residuals`` query's parameters (``track=T1;limit=50``).

    Unknown parameters and a limit that is not a number are ignored (the defaults: every
    track, ``MAX_RESIDUALS_ANSWER``); the limit is held to 0..``MAX_RESIDUALS_ANSWER``.
    """
    track: str | None = None
    limit = MAX_RESIDUALS_ANSWER
    for part in parameters.split(";")[:16]:
        name, _, value = part.partition("=")
        if name == "track" and 0 < len(value) <= 64:
            track = value
        elif name == "limit" and value.isdigit() and len(value) <= 9:
            limit = min(int(value), MAX_RESIDUALS_ANSWER)
    return track, limit


def _ns(seconds: float | None) -> int | None:
    return None if seconds is None else int(seconds * 1_000_000_000)


def _check_report_key(keys: LineKeys, topic: str, report: ReportedSettings) -> None:
    """``InputError`` if a report arrived on another unit's key than the one it names."""
    named = keys.device_of(topic, "reported")
    if named is not None and named != report.lubricator:
        raise InputError(
            f"report names lubricator {report.lubricator!r} but arrived on {topic}: a unit "
            f"reports on {keys.device_reported(report.lubricator)}"
        )
