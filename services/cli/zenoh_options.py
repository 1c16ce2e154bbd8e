"""The Zenoh options every networked subcommand shares (daemon, api, record, replay)."""

import argparse
from pathlib import Path

from services.bus.settings import ZenohSettings


def add_zenoh_arguments(
    parser: argparse.ArgumentParser, *, connect_required: bool = False, connect_help: str | None = None,
    listen_help: str | None = None,
) -> None:
    """``--zenoh-config``, ``--mode``, ``--listen``, ``--connect``, ``--no-multicast``, ``--reconnect-max-s``.

    ``connect_required``: the subcommand cannot work without an endpoint to connect to
    (``api`` reads a daemon elsewhere).
    """
    group = parser.add_argument_group("Zenoh")
    group.add_argument(
        "--zenoh-config", type=Path, default=None, metavar="FILE",
        help="Zenoh JSON5 config file to start from; the options below override it",
    )
    group.add_argument(
        "--mode", choices=("peer", "client", "router"), default=None,
        help="Zenoh mode (default peer; client needs --connect to a router)",
    )
    group.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help=listen_help or "endpoint to listen on, e.g. tcp/127.0.0.1:7447; repeatable",
    )
    group.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", required=connect_required,
        help=connect_help or "endpoint of a router or peer to connect to, e.g. "
        "tcp/127.0.0.1:7447; repeatable",
    )
    group.add_argument("--no-multicast", action="store_true", help="turn off multicast scouting")
    group.add_argument(
        "--reconnect-max-s", type=float, default=None, metavar="S",
        help="longest wait between tries to reach a lost router or peer (default 4)",
    )


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    """Environment Zenoh settings (``LUBTWIN_ZENOH_*``) overridden by the command line."""
    base = ZenohSettings()
    changes: dict[str, object] = {}
    if args.zenoh_config is not None:
        changes["config_file"] = args.zenoh_config
    if args.mode is not None:
        changes["mode"] = args.mode
    if args.listen:
        changes["listen"] = tuple(args.listen)
    if args.connect:
        changes["connect"] = tuple(args.connect)
    if args.reconnect_max_s is not None:
        changes["reconnect_max_s"] = args.reconnect_max_s
    if args.no_multicast:
        changes["multicast_scouting"] = False
    return ZenohSettings.model_validate({**base.model_dump(), **changes})
