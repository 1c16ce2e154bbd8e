"""``lubtwin daemon``: argument parsing around ``services.daemon.daemon``, and its API."""

import argparse
import sys
from pathlib import Path

from schemas.line import LineConfig
from schemas.loading import load_line
from services.api import ApiServer, ApiServerError, LocalSource, create_app, parse_http
from services.api.server import DEFAULT_HTTP
from services.bus.settings import ZenohSettings
from services.cli.exits import fail
from services.cli.signals import stop_on_signals, wait_until
from services.cli.zenoh_options import add_zenoh_arguments, zenoh_endpoints, zenoh_settings
from services.daemon.collector import freeze_start_objects
from services.daemon.daemon import Daemon, DaemonError
from services.daemon.journal import JournalError
from services.daemon.multi import FleetDaemon, network_share, parse_share
from services.daemon.settings import DaemonSettings
from services.daemon.state_lock import StateDirLocked


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``daemon``."""
    parser = subparsers.add_parser(
        "daemon",
        help="run the live twin: events in over Zenoh, friction field out",
        description="Run the twin daemon. The command key that authorises lubricator "
        "commands is read from the environment (LUBTWIN_COMMAND_KEY), never from arguments.",
    )
    parser.add_argument(
        "--config", action="append", default=None, metavar="LINE",
        help="line config (path or name in configs/lines/); repeat for several lines, which "
        "then share one journal in --state-dir",
    )
    add_fleet_arguments(parser)
    parser.add_argument(
        "--state-dir", type=Path, default=None, metavar="DIR",
        help="journal, snapshots and (unless --log-dir) MCAP logs (default ./state)",
    )
    add_zenoh_arguments(parser, listen_help=(
        "endpoint to listen on; repeatable. Default: a free port on 127.0.0.1 (loopback "
        "only), unless --zenoh-config sets one; a tcp/<ip>:0 port is picked free. The "
        "endpoints are printed when the daemon is ready"
    ))
    parser.add_argument(
        "--as-line", default=None, metavar="NAME",
        help="serve the (single) line config under another name, e.g. beside the live twin",
    )
    parser.add_argument(
        "--from-mcap", type=Path, default=None, metavar="FILE",
        help="start (with an empty --state-dir) from the twin state a day file begins with",
    )
    parser.add_argument(
        "--accept-old-model", action="store_true", default=None,
        help="start from a saved state written by an older model version, running it on "
        "under this one (refused otherwise; LUBTWIN_ACCEPT_OLD_MODEL)",
    )
    parser.add_argument(
        "--log-dir", type=Path, default=None, metavar="DIR",
        help="MCAP day logs (default <state-dir>/mcap, i.e. the mcap folder in --state-dir)",
    )
    parser.add_argument("--no-mcap-log", action="store_true", help="do not log to MCAP")
    parser.add_argument(
        "--ensemble-members", type=int, default=None, metavar="N",
        help="assimilation ensemble members per line, 0..64 (0: off; default: the line "
        "config's parameters.ensemble.members if set, else 0: off; LUBTWIN_ENSEMBLE_MEMBERS)",
    )
    parser.add_argument(
        "--reorder-window", type=float, default=None, metavar="S",
        help="event time within which a late event is put in its place (default 120 s)",
    )
    parser.add_argument(
        "--dispense-wait", type=float, default=None, metavar="S",
        help="event time a dispense waits for its train's passage (default: the line's own, "
        "1800 s or twice its longest nominal run time, whichever is longer)",
    )
    parser.add_argument(
        "--dedupe-horizon", type=float, default=None, metavar="S",
        help="event time an accepted id is remembered against re-sends (default 7 days)",
    )
    parser.add_argument(
        "--checkpoint-every", type=int, default=None, metavar="K",
        help="keep a track's full state for roll-back every K history items, 1..1024 "
        "(default 16; LUBTWIN_CHECKPOINT_EVERY): less memory per item, a late event "
        "re-applies up to K - 1 items more; the result is the same for every K",
    )
    parser.add_argument(
        "--contact-cache-mb", type=float, default=None, metavar="MB",
        help="cap of each line's cached off-nominal contact bins in MiB (default 64; "
        "LUBTWIN_CONTACT_CACHE_MB): less memory, more re-estimates, the same results",
    )
    parser.add_argument(
        "--reading-horizon-h", type=float, default=None, metavar="H",
        help="event time behind the watermark within which a late field reading is predicted "
        "from the state as of its time (default 48 h; LUBTWIN_READING_HORIZON_S in s); older "
        "ones from the newest state, marked as_of arrival; 0: none",
    )
    parser.add_argument(
        "--confirm-timeout", type=float, default=None, metavar="S",
        help="event time a desired lubricator setting may wait for its unit's report before "
        "it is flagged unconfirmed (default 900 s)",
    )
    parser.add_argument(
        "--max-future-skew", type=float, default=None, metavar="S",
        help="refuse an event timed more than this ahead of this machine's clock, reason on "
        "errors, nothing journaled (default 3600 s)",
    )
    parser.add_argument(
        "--max-past-age", type=float, default=None, metavar="S",
        help="refuse an event timed more than this behind this machine's clock, e.g. 604800 "
        "for 7 days (default: no check; a recorded day replayed onto the bus is old)",
    )
    parser.add_argument(
        "--no-skew-check", action="store_true",
        help="take events whatever their time against this machine's clock",
    )
    parser.add_argument(
        "--queue-max", type=int, default=None, metavar="N",
        help="messages the inbound queue holds; a full queue makes the bus callback wait "
        "--queue-block seconds, then drops the message, counted in /metrics (default 10000)",
    )
    parser.add_argument(
        "--queue-block", type=float, default=None, metavar="S",
        help="how long a bus callback waits for room in a full inbound queue (default 0.5 s)",
    )
    parser.add_argument(
        "--max-message-size", type=int, default=None, metavar="BYTES",
        help="largest message Zenoh takes from the network, larger ones dropped unread "
        "(transport/link/rx/max_message_size; default 1048576 in the daemon)",
    )
    parser.add_argument(
        "--snapshots-keep", type=int, default=None, metavar="N",
        help="snapshots kept per line; the journal is kept back to the oldest (default 3)",
    )
    parser.add_argument(
        "--no-compact", action="store_true", help="keep every journal entry (no compaction)",
    )
    parser.add_argument(
        "--log-keep-days", type=int, default=None, metavar="DAYS",
        help="keep this many service days of MCAP day logs per line (default: all)",
    )
    parser.add_argument(
        "--log-max-mb", type=float, default=None, metavar="MB",
        help="keep each line's MCAP day logs under this total size, oldest removed first",
    )
    parser.add_argument(
        "--command-key-id", default=None, metavar="KID",
        help="the id (kid) senders sign with LUBTWIN_COMMAND_KEY under (default 'default'; "
        "LUBTWIN_COMMAND_KEY_ID)",
    )
    parser.add_argument(
        "--command-keyring", type=Path, default=None, metavar="FILE",
        help="YAML file of further command keys, 'kid: key' per line, re-read when it changes "
        "(rotation without restart; LUBTWIN_COMMAND_KEYRING)",
    )
    parser.add_argument(
        "--command-window", type=float, default=None, metavar="S",
        help="refuse a signed command signed further than this from the daemon's clock; "
        "nonces are kept this long against replay (default 30 s; LUBTWIN_COMMAND_WINDOW_S)",
    )
    parser.add_argument(
        "--http", default=None, metavar="HOST:PORT",
        help=f"serve the REST API here, in this process (port 0: a free port); default "
        f"{DEFAULT_HTTP}, and if that is taken the daemon runs without the API and says so",
    )
    parser.add_argument(
        "--standby", action="store_true",
        help="run as the hot standby of the line's daemon (README, Hot standby): follow it with "
        "an own --state-dir, publish nothing, take over when its token goes (LUBTWIN_STANDBY)",
    )
    parser.add_argument("--no-http", action="store_true", help="do not serve the REST API")
    parser.add_argument(
        "--alarm-traction-mu", type=float, default=None, metavar="MU",
        help="top-of-rail mu below which a stretch raises a traction alarm, for every line "
        "(default: each line config's alarms.traction_mu, 0.15; LUBTWIN_ALARM_TRACTION_MU)",
    )
    parser.add_argument(
        "--alarm-braking-mu", type=float, default=None, metavar="MU",
        help="top-of-rail mu below which a stretch raises a braking alarm, for every line "
        "(default: each line config's alarms.braking_mu, 0.09; LUBTWIN_ALARM_BRAKING_MU)",
    )
    parser.add_argument(
        "--no-alarms", action="store_true",
        help="do not evaluate or publish alarms (LUBTWIN_ALARMS=false)",
    )
    parser.set_defaults(run=command)


def settings_from_args(args: argparse.Namespace) -> DaemonSettings:
    """Environment settings overridden by the command line."""
    base = DaemonSettings()
    # loopback unless told otherwise, and ports a reader can be told (ZenohSettings.listening)
    listening = zenoh_settings(args).listening()
    changes: dict[str, object] = {"zenoh": listening}
    if args.state_dir is not None:
        changes["state_dir"] = args.state_dir
    if args.reorder_window is not None:
        changes["reorder_window_s"] = args.reorder_window
    if args.dispense_wait is not None:
        changes["dispense_wait_s"] = args.dispense_wait
    if args.reading_horizon_h is not None:
        changes["reading_horizon_s"] = args.reading_horizon_h * 3600.0
    if args.from_mcap is not None:
        changes["from_mcap"] = args.from_mcap
    options = {
        "dedupe_horizon": "dedupe_horizon_s", "snapshots_keep": "snapshots_keep",
        "confirm_timeout": "confirm_timeout_s", "checkpoint_every": "checkpoint_every",
        "ensemble_members": "ensemble_members",
        "contact_cache_mb": "contact_cache_mb",
        "max_future_skew": "max_future_skew_s", "max_past_age": "max_past_age_s",
        "queue_max": "queue_max", "queue_block": "queue_block_s",
        "log_keep_days": "log_keep_days", "log_max_mb": "log_max_mb",
        "command_key_id": "command_key_id", "command_keyring": "command_keyring",
        "command_window": "command_window_s",
        "alarm_traction_mu": "alarm_traction_mu", "alarm_braking_mu": "alarm_braking_mu",
    }
    for option, setting in options.items():
        if getattr(args, option) is not None:
            changes[setting] = getattr(args, option)
    if args.accept_old_model:
        changes["accept_old_model"] = True
    if args.no_skew_check:
        changes["max_future_skew_s"] = changes["max_past_age_s"] = None
    if args.max_message_size is not None:  # validated: the bound holds for the option too
        changes["zenoh"] = ZenohSettings.model_validate(
            {**listening.model_dump(), "max_message_bytes": args.max_message_size}
        )
    if args.no_compact:
        changes["compact_journal"] = False
    if args.log_dir is not None:
        changes["log_dir"] = args.log_dir
    if args.no_mcap_log:
        changes["mcap_log"] = False
    if args.no_alarms:
        changes["alarms"] = False
    if args.standby:
        changes["standby"] = True
    return DaemonSettings.model_validate({**base.model_dump(), **changes})


def add_fleet_arguments(parser: argparse.ArgumentParser, *, serving: bool = True) -> None:
    """``--line``, ``--network``, ``--share``: the lines of a fleet (``services.daemon.multi``).

    ``serving``: the daemon's wording (each line its own state directory); else the API's.
    """
    own = (" served with its own journal and state directory <state-dir>/<line id>"
           if serving else " the API serves")
    parser.add_argument(
        "--line", action="append", default=None, metavar="LINE",
        help=f"a line config (path or name in configs/lines/){own}; repeatable",
    )
    parser.add_argument(
        "--network", type=Path, default=None, metavar="DIR",
        help="the lines of a network directory (DIR/lines/*.yaml), all or --share K/N of them",
    )
    parser.add_argument(
        "--share", default=None, metavar="K/N",
        help="with --network: the K-th of N shares of its lines, balanced by track length "
        "(every process computes the same split)",
    )


def fleet_configs(args: argparse.Namespace) -> list[LineConfig] | None:
    """The configs of ``--line``/``--network [--share]``; None if neither is given."""
    # getattr: a namespace built by hand (tests, other subcommands) may have only --config
    lines = getattr(args, "line", None) or []
    network, share = getattr(args, "network", None), getattr(args, "share", None)
    if share is not None and network is None:
        raise DaemonError("--share K/N splits the lines of --network DIR: give --network too")
    if not lines and network is None:
        return None
    if args.config:
        raise DaemonError(
            "give the lines either with --config or with --line/--network, not both (a "
            "daemon keeps --config lines in one journal, --line/--network lines each in its "
            "own state directory)"
        )
    if args.as_line is not None:
        raise DaemonError("--as-line renames the one line of a single --config")
    try:
        configs = [load_line(name) for name in lines]
        if network is not None:
            configs += network_share(network, parse_share(share or "1/1"))
    except ValueError as exc:  # ConfigError and a bad --share are ValueErrors
        raise DaemonError(str(exc)) from None
    return configs


def configs_from_args(args: argparse.Namespace) -> list[LineConfig]:
    """The line configs, renamed with ``--as-line`` where asked."""
    fleet = fleet_configs(args)
    if fleet is not None:
        return fleet
    if not args.config:
        raise DaemonError("give the lines: --config LINE, --line LINE or --network DIR")
    configs = [load_line(name) for name in args.config]
    if args.as_line is not None:
        if len(configs) != 1:
            raise DaemonError("--as-line renames one line: give exactly one --config with it")
        configs = [configs[0].model_copy(update={"id": args.as_line})]
        LineConfig.model_validate(configs[0].model_dump())  # the new name must be valid too
    return configs


def _serve_api(daemon: Daemon, http: str | None) -> ApiServer | None:
    """The API on ``http``, up before the daemon (``/ready`` says when the twin is loaded).

    An address given is served or the daemon does not start; the default address, when it
    is taken (another daemon on this host), leaves the daemon running without the API.
    """
    host, port = parse_http(http or DEFAULT_HTTP)
    app = create_app(LocalSource(daemon), open_source=False)
    try:
        return ApiServer(app, host, port).start()
    except ApiServerError as exc:
        if http is not None:
            raise
        print(f"lubtwin daemon: warning: {exc}; running without the API", file=sys.stderr)
        return None


def start_with_api(
    settings: DaemonSettings, configs: list[LineConfig], http: str | None, *, serve: bool = True
) -> tuple[Daemon, ApiServer | None]:
    """Start a daemon and (if ``serve``) its API on ``http``; nothing left running on error."""
    server: ApiServer | None = None
    try:
        daemon = Daemon(settings, configs)
        if serve:
            server = _serve_api(daemon, http)
        daemon.start()
    except BaseException:
        if server is not None:
            server.stop()
        raise
    return daemon, server


START_ERRORS = (DaemonError, JournalError, StateDirLocked, ApiServerError, ValueError)
"""Why a daemon may not start: reported as one message, exit code 2."""


def command(args: argparse.Namespace) -> int:
    """Run until SIGINT or SIGTERM; state is saved on the way out."""
    try:
        settings = settings_from_args(args)
    except ValueError as exc:  # a setting out of its bounds: pydantic names it and why
        return fail("daemon", exc)
    try:
        configs = configs_from_args(args)
    except (DaemonError, ValueError) as exc:
        return fail("daemon", exc)
    if fleet_configs(args) is not None:
        if args.http is not None:
            return fail("daemon", "--http: a daemon of --line/--network lines serves no API "
                        "in its process; run `lubtwin api --network DIR` (or --line ...) "
                        "connected to the same routers")
        return run_fleet(settings, configs)
    with stop_on_signals() as stop:
        try:
            daemon, server = start_with_api(settings, configs, args.http, serve=not args.no_http)
        except START_ERRORS as exc:
            return fail("daemon", exc)
        freeze_start_objects()  # before "ready": no collection over them on a passage
        role = "" if daemon.standby is None else f" (hot standby of {daemon.standby.leader})"
        print(f"lubtwin daemon ready: lines {', '.join(sorted(daemon.lines))}{role}", flush=True)
        print(f"lubtwin daemon: {zenoh_endpoints(settings.zenoh)}", flush=True)
        if server is not None:
            print(f"lubtwin daemon: API on {server.url} (docs at {server.url}/docs)", flush=True)
        try:
            wait_until(stop)
        finally:
            if server is not None:
                server.stop()
            daemon.stop()
    print("lubtwin daemon stopped, state saved", flush=True)
    return 0


def run_fleet(settings: DaemonSettings, configs: list[LineConfig]) -> int:
    """Serve the lines each in its own state directory on one session, until a signal."""
    with stop_on_signals() as stop:
        try:
            fleet = FleetDaemon(settings, configs)
            fleet.start()
        except START_ERRORS as exc:
            return fail("daemon", exc)
        freeze_start_objects()
        print(f"lubtwin daemon ready: lines {', '.join(fleet.lines)}", flush=True)
        print(f"lubtwin daemon: {zenoh_endpoints(settings.zenoh)}; each line's state in "
              f"{settings.state_dir}/<line>", flush=True)
        try:
            wait_until(stop)
        finally:
            fleet.stop()
    print("lubtwin daemon stopped, state saved", flush=True)
    return 0
