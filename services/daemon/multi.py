"""A daemon process serving a share of a network's lines, each line on its own (issue 18).

``lubtwin daemon --line A --line B`` (or ``--network DIR --share K/N``) runs a ``FleetDaemon``:
one ``services.daemon.daemon.Daemon`` per line — its own handler, worker thread, journal and
state directory ``<state-dir>/<line>`` (so its own state lock) — all on one Zenoh session (in
client mode to a router, in a deployment). Each line keeps what a single-line daemon has: its
liveliness token ``lubtwin/<line>/daemon/<zid>`` (every line's token names the shared
session, which is the one that answers), the single-holder check at start, its queryables,
publishers and MCAP day logs (``<log-dir>/<line>`` when ``--log-dir`` is given).

A line's state directory is the same whichever process serves it: moving a line to another
daemon process is stopping it in one and starting it in the other with the directory.

``--network DIR`` takes every ``DIR/lines/*.yaml``; ``--share K/N`` the K-th of N shares,
balanced by track length (a daemon's work grows with the metres of rail it serves): the
lines longest first, each to the share with the fewest metres so far (ties: the lower share),
so the split is a function of the directory alone and every process computes the same one.
"""

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import zenoh

from schemas.line import LineConfig
from schemas.loading import ConfigError, load_line
from services.bus.settings import DAEMON_MAX_MESSAGE_BYTES
from services.daemon.allocator import TRIM_EVERY_S, AllocatorTrim
from services.daemon.daemon import Daemon, DaemonError
from services.daemon.settings import STANDBY_MAX_MESSAGE_BYTES, DaemonSettings

log = logging.getLogger(__name__)

NETWORK_LINES = "lines"
"""Where a network directory holds its line configs (``DIR/lines/*.yaml``)."""
MAX_NETWORK_LINES = 1000
"""Most line configs a network directory may hold (a bound on what one start loads)."""
MAX_SHARES = 1000
"""Most shares a network may be split into."""

_SHARE = re.compile(r"^(\d{1,4})/(\d{1,4})$")


@dataclass(frozen=True)
class Share:
    """The ``index``-th (1-based) of ``count`` shares of a network's lines."""

    index: int
    count: int

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def parse_share(text: str) -> Share:
    """``K/N`` as a ``Share``; ``ValueError`` saying what was expected otherwise."""
    match = _SHARE.match(text.strip())
    if match is None:
        raise ValueError(f"--share {text!r}: expected K/N, e.g. 1/3 (the first of three shares)")
    index, count = int(match[1]), int(match[2])
    if not 1 <= count <= MAX_SHARES or not 1 <= index <= count:
        raise ValueError(
            f"--share {text!r}: expected 1 <= K <= N <= {MAX_SHARES} (K is the share served)"
        )
    return Share(index, count)


def network_line_paths(root: Path) -> list[Path]:
    """The line configs of a network directory, ``root/lines/*.yaml``, sorted by name."""
    folder = Path(root) / NETWORK_LINES
    if not folder.is_dir():
        raise DaemonError(f"--network {root}: no {NETWORK_LINES}/ folder of line configs in it")
    paths = sorted(folder.glob("*.yaml"))
    if not paths:
        raise DaemonError(f"--network {root}: {folder} holds no line config (*.yaml)")
    if len(paths) > MAX_NETWORK_LINES:
        raise DaemonError(
            f"--network {root}: {len(paths)} line configs, more than the {MAX_NETWORK_LINES} "
            "a daemon start loads"
        )
    return paths


def line_metres(config: LineConfig) -> float:
    """Metres of track of a line (a ``reverse_of`` track counts its base's length)."""
    return sum(config.track_length_m(track.id) for track in config.tracks)


def split_shares(configs: list[LineConfig], count: int) -> list[list[LineConfig]]:
    """The lines in ``count`` shares balanced by track length (module docs), ids sorted."""
    shares: list[list[LineConfig]] = [[] for _ in range(count)]
    load = [0.0] * count
    for config in sorted(configs, key=lambda c: (-line_metres(c), c.id)):
        k = min(range(count), key=lambda i: (load[i], i))
        shares[k].append(config)
        load[k] += line_metres(config)
    return [sorted(share, key=lambda c: c.id) for share in shares]


def network_share(root: Path, share: Share) -> list[LineConfig]:
    """The configs of ``share`` of the network in ``root``; ``DaemonError`` if it is empty."""
    configs = []
    for path in network_line_paths(root):
        try:
            configs.append(load_line(path))
        except ConfigError as exc:
            raise DaemonError(f"--network {root}: {exc}") from None
    names = [c.id for c in configs]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise DaemonError(f"--network {root}: line ids {twice} appear in more than one config")
    chosen = split_shares(configs, share.count)[share.index - 1]
    if not chosen:
        raise DaemonError(
            f"--share {share}: the network in {root} has {len(configs)} lines, so share "
            f"{share.index} of {share.count} is empty; use at most {len(configs)} shares"
        )
    return chosen


def line_settings(settings: DaemonSettings, line: str) -> DaemonSettings:
    """A line's own settings: state directory (and log directory, if given) ``.../<line>``."""
    changes: dict[str, object] = {"state_dir": settings.state_dir / line}
    if settings.log_dir is not None:
        changes["log_dir"] = settings.log_dir / line
    return settings.model_copy(update=changes)


class FleetDaemon:
    """Several lines, a ``Daemon`` each (own state directory), on one Zenoh session."""

    def __init__(
        self, settings: DaemonSettings, configs: list[LineConfig], *,
        trim_every_s: float | None = TRIM_EVERY_S,
    ) -> None:
        """Load the lines (each state directory locked); ``start`` serves them.

        ``trim_every_s``: give the allocator's free pages back that often (None: never, and
        the allocator's heaps are not capped; ``services.daemon.allocator``).
        """
        names = [c.id for c in configs]
        if not names:
            raise DaemonError("a fleet daemon needs at least one line")
        if len(set(names)) != len(names):
            raise DaemonError(f"line names {names} must be unique")
        if settings.from_mcap is not None:
            raise DaemonError(
                "--from-mcap starts one line from a day file: give it with a single --config"
            )
        self.settings = settings
        self.session: zenoh.Session | None = None
        self.daemons: dict[str, Daemon] = {}
        # before the lines' threads exist: the heap cap holds for the threads made after it
        self.allocator = (AllocatorTrim(trim_every_s) if trim_every_s is not None else None)
        try:  # every state directory locked before any line starts: all or nothing
            for config in configs:
                self.daemons[config.id] = Daemon(line_settings(settings, config.id), [config])
        except BaseException:
            self._release()
            raise

    @property
    def lines(self) -> list[str]:
        """The served lines' names, sorted."""
        return sorted(self.daemons)

    @property
    def storage_fault(self) -> str | None:
        """Every line's storage fault, ``<line>: why``; None if none has one."""
        faults = [f"{name}: {d.storage_fault}" for name, d in sorted(self.daemons.items())
                  if d.storage_fault is not None]
        return "; ".join(faults) or None

    def start(self) -> None:
        """Open the session, then start every line on it (all or nothing)."""
        # timestamped, as a single daemon's: the fields' advanced publishers need it; a
        # standby takes each leader's whole state as one message, as a single one does
        # (with the daemon's 1 MiB a line's state of a few hours was dropped: the follower
        # never started and the line went unserved after the take-over, test_standby_fleet)
        largest = STANDBY_MAX_MESSAGE_BYTES if self.settings.standby else DAEMON_MAX_MESSAGE_BYTES
        self.session = zenoh.open(self.settings.zenoh.zenoh_config(
            timestamping=True, max_message_bytes=largest
        ))
        started: list[Daemon] = []
        try:
            for name in self.lines:
                daemon = self.daemons[name]
                daemon.start(self.session)
                started.append(daemon)
        except BaseException:
            for daemon in reversed(started):
                daemon.stop()
            self._release(skip=started)
            self._close_session()
            raise
        if self.allocator is not None:
            self.allocator.start()
        log.info("lubtwin fleet daemon ready: %d lines %s", len(self.daemons), self.lines)

    def stop(self) -> None:
        """Stop every line (each saves its state), then leave the network."""
        if self.allocator is not None:
            self.allocator.stop()
        for name in self.lines:
            try:
                self.daemons[name].stop()
            except Exception:  # noqa: BLE001 - the other lines still save their state
                log.exception("stopping line %s failed", name)
        self._close_session()

    def _release(self, skip: list[Daemon] | None = None) -> None:
        for daemon in self.daemons.values():
            if skip is None or daemon not in skip:
                daemon.release()

    def _close_session(self) -> None:
        if self.session is not None:
            self.session.close()  # type: ignore[no-untyped-call]
            self.session = None
