"""``lubtwin api``: the REST API in its own process, reading a daemon's twin over Zenoh.

The state comes from the daemon's ``state/summary``, ``state/<field>/<track>/<rail>`` and
``state/snapshot`` queryables, changes go through its ``command/lubricator`` queryable, so
API and daemon can run on different machines and several API processes can serve one twin.
The API key is the daemon's command key, read from the environment
(``LUBTWIN_COMMAND_KEY``), never from arguments.
"""

import argparse
import signal
import sys
import threading
from types import FrameType

from services.api import ApiServer, ApiServerError, ApiSettings, ZenohSource, create_app, parse_http
from services.bus.settings import ZenohSettings
from services.cli.daemon import configs_from_args
from services.daemon.daemon import DaemonError

DEFAULT_API_HTTP = "127.0.0.1:8001"
"""Default address of an API process (the daemon's own API defaults to port 8000)."""


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``api``."""
    parser = subparsers.add_parser(
        "api",
        help="serve the REST API from a separate process, reading the twin over Zenoh",
        description="Serve the REST API (state, lubricators, what-if) of lines a daemon runs "
        "elsewhere, reading the twin over Zenoh. The API key that authorises lubricator "
        "changes is the daemon's command key, read from LUBTWIN_COMMAND_KEY.",
    )
    parser.add_argument(
        "--connect", action="append", required=True, metavar="ENDPOINT",
        help="Zenoh endpoint of the daemon (or a router), e.g. tcp/127.0.0.1:7447; repeatable",
    )
    parser.add_argument(
        "--config", action="append", required=True, metavar="LINE",
        help="the line config the daemon serves (path or name in configs/lines/); repeatable",
    )
    parser.add_argument(
        "--as-line", default=None, metavar="NAME",
        help="the name the daemon serves the (single) config under",
    )
    parser.add_argument(
        "--http", default=DEFAULT_API_HTTP, metavar="HOST:PORT",
        help=f"where to serve HTTP (default {DEFAULT_API_HTTP}; port 0 picks a free port)",
    )
    parser.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config")
    parser.add_argument("--mode", choices=("peer", "client"), default=None)
    parser.add_argument("--no-multicast", action="store_true", help="turn off multicast scouting")
    parser.set_defaults(handler=command)


def zenoh_settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    """Environment settings (``LUBTWIN_ZENOH_...``) overridden by the command line."""
    base = ZenohSettings()
    changes: dict[str, object] = {"connect": tuple(args.connect)}
    if args.zenoh_config is not None:
        changes["config_file"] = args.zenoh_config
    if args.mode is not None:
        changes["mode"] = args.mode
    if args.no_multicast:
        changes["multicast_scouting"] = False
    return ZenohSettings.model_validate({**base.model_dump(), **changes})


def command(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM."""
    try:
        host, port = parse_http(args.http)
        configs = configs_from_args(args)
    except (ValueError, DaemonError) as exc:
        print(f"lubtwin api: error: {exc}", file=sys.stderr)
        return 2
    settings = ApiSettings()
    source = ZenohSource(zenoh_settings_from_args(args), configs, settings)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        source.open()  # warm up and connect before serving; the lifespan closes it
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
        print(f"lubtwin api: error: cannot join the Zenoh network: {exc}", file=sys.stderr)
        return 2
    try:
        server = ApiServer(create_app(source, settings), host, port).start()
    except ApiServerError as exc:
        source.close()
        print(f"lubtwin api: error: {exc}", file=sys.stderr)
        return 2
    lines = ", ".join(source.line_ids)
    print(
        f"lubtwin api serving {server.url} (docs at {server.url}/docs): lines {lines} over "
        f"Zenoh via {', '.join(args.connect)}",
        flush=True,
    )
    try:
        while not stop.wait(0.5):
            pass
    finally:
        server.stop()
    print("lubtwin api stopped", flush=True)
    return 0
