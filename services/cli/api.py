"""``lubtwin api``: the REST API in its own process, reading a daemon's twin over Zenoh.

The state comes from the daemon's ``state/summary``, ``state/<field>/<track>/<rail>`` and
``state/snapshot`` queryables, changes go through its ``command/lubricator`` queryable, so
API and daemon can run on different machines and several API processes can serve one twin.
The API key is the daemon's command key, read from the environment
(``LUBTWIN_COMMAND_KEY``), never from arguments.
"""

import argparse
from typing import Any

from pydantic import ValidationError

from services.api import ApiServer, ApiServerError, ApiSettings, ZenohSource, create_app, parse_http
from services.cli.daemon import add_fleet_arguments, configs_from_args
from services.cli.exits import fail
from services.cli.signals import stop_on_signals, wait_until
from services.cli.zenoh_options import add_zenoh_arguments, joined_settings
from services.daemon.daemon import DaemonError
from twin.ensemble import with_members

DEFAULT_API_HTTP = "127.0.0.1:8001"
"""Default address of an API process (the daemon's own API defaults to port 8000)."""


HTTP_OPTIONS = (
    ("--live-max-streams", "live_max_streams", int,
     "live streams of the page open at once, beyond which a new one gets 429 (default 64; "
     "env LUBTWIN_API_LIVE_MAX_STREAMS)"),
    ("--whatif-per-client", "whatif_per_client", int,
     "what-ifs one client address may have running or waiting, beyond which it gets 429 "
     "(default 2; env LUBTWIN_API_WHATIF_PER_CLIENT)"),
    ("--audit-entries", "audit_entries", int,
     "commands kept per line in the audit trail, GET /v1/lines/{line}/audit (default 1000; "
     "env LUBTWIN_API_AUDIT_ENTRIES)"),
    ("--key-fail-delay", "key_fail_delay_s", float,
     "seconds a client waits after its first wrong API key before the next is compared, "
     "doubled per further wrong key (default 1; env LUBTWIN_API_KEY_FAIL_DELAY_S)"),
    ("--key-fail-max-delay", "key_fail_max_delay_s", float,
     "longest such wait in seconds (default 300; env LUBTWIN_API_KEY_FAIL_MAX_DELAY_S)"),
    ("--http-limit-concurrency", "http_limit_concurrency", int,
     "connections and requests served at once, beyond which uvicorn answers 503 (default "
     "256; env LUBTWIN_API_HTTP_LIMIT_CONCURRENCY)"),
    ("--http-keep-alive", "http_keep_alive_s", int,
     "seconds an idle keep-alive connection stays open (default 5; env "
     "LUBTWIN_API_HTTP_KEEP_ALIVE_S)"),
    ("--http-max-header-bytes", "http_max_header_bytes", int,
     "largest request line and headers buffered, in bytes (default 16384; env "
     "LUBTWIN_API_HTTP_MAX_HEADER_BYTES)"),
)
"""Options of ``ApiSettings`` fields: flag, field, type, help."""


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
        "--config", action="append", default=None, metavar="LINE",
        help="the line config the daemon serves (path or name in configs/lines/); repeatable",
    )
    add_fleet_arguments(parser, serving=False)
    parser.add_argument(
        "--as-line", default=None, metavar="NAME",
        help="the name the daemon serves the (single) config under",
    )
    parser.add_argument(
        "--http", default=DEFAULT_API_HTTP, metavar="HOST:PORT",
        help=f"where to serve HTTP (default {DEFAULT_API_HTTP}; port 0 picks a free port)",
    )
    parser.add_argument(
        "--command-key-id", default=None, metavar="KID",
        help="the key id (kid) commands are signed under towards the daemon; its keyring must "
        "hold it with LUBTWIN_COMMAND_KEY (default 'default'; LUBTWIN_COMMAND_KEY_ID)",
    )
    parser.add_argument(
        "--allowed-host", action="append", default=None, metavar="NAME",
        help="a host name clients may use in the Host header, beyond the loopback names and "
        "the address served (a DNS-rebinding guard; '*' allows any); repeatable; env "
        "LUBTWIN_API_ALLOWED_HOSTS",
    )
    for flag, dest, kind, text in HTTP_OPTIONS:
        parser.add_argument(flag, dest=dest, type=kind, default=None, help=text)
    add_zenoh_arguments(
        parser, connect_required=True,
        connect_help="Zenoh endpoint of the daemon (or a router), e.g. tcp/127.0.0.1:7447; "
        "repeatable",
    )
    parser.set_defaults(run=command)


def command(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM."""
    try:
        host, port = parse_http(args.http)
        # the daemon's default ensemble (twin.ensemble.with_members: a config's own value
        # wins), so this process restores the daemon's state with its members
        configs = [with_members(c, None) for c in configs_from_args(args)]
    except (ValueError, DaemonError) as exc:
        return fail("api", exc)
    try:
        given: dict[str, Any] = {
            dest: getattr(args, dest) for _, dest, _, _ in HTTP_OPTIONS
            if getattr(args, dest) is not None
        }
        if args.allowed_host is not None:
            given["allowed_hosts"] = tuple(args.allowed_host)
        settings = ApiSettings(**given)
    except ValueError as exc:  # pydantic's ValidationError: a weak key, a bad setting
        return fail("api", exc)
    if args.command_key_id is not None:
        try:
            settings = ApiSettings.model_validate(
                {**settings.model_dump(), "command_key_id": args.command_key_id}
            )
        except ValidationError:
            return fail("api", f"--command-key-id {args.command_key_id!r}: expected 1-64 of "
                        "A-Z a-z 0-9 _ . -")
    source = ZenohSource(joined_settings(args, "api"), configs, settings)
    with stop_on_signals() as stop:
        try:
            source.open()  # warm up and connect before serving; the lifespan closes it
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
            return fail("api", f"cannot join the Zenoh network: {exc}")
        try:
            server = ApiServer(create_app(source, settings), host, port).start()
        except ApiServerError as exc:
            source.close()
            return fail("api", exc)
        lines = ", ".join(source.line_ids)
        print(
            f"lubtwin api serving {server.url} (docs at {server.url}/docs): lines {lines} over "
            f"Zenoh via {', '.join(args.connect)}",
            flush=True,
        )
        try:
            wait_until(stop)
        finally:
            server.stop()
    print("lubtwin api stopped", flush=True)
    return 0
