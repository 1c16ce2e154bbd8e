"""The Zenoh options every networked subcommand shares (daemon, api, record, replay).

Unless told otherwise, every subcommand's peer listens on a free loopback port only
(``ZenohSettings.listening``) and does not scout by multicast; each prints where it listens.
An endpoint beyond loopback without TLS and access control is refused at start unless
``--insecure-listen`` (``ZenohSettings.check_listen``).

Router failover is Zenoh's own (``tests/services/daemon/test_router_failover.py``): a client
given several ``--connect`` endpoints (Zenoh's ``connect/endpoints``) opens its session to the
first that answers, in the order given, and when that link closes it opens one to the next
that answers, re-declaring its subscribers, queryables and liveliness tokens there; between
tries it waits ``connect/retry`` (``period_init_ms`` up to ``period_max_ms`` =
``--reconnect-max-s``). Nothing more is configured here for it.
"""

import argparse
from pathlib import Path

from services.bus.settings import ZenohSettings


def add_zenoh_arguments(
    parser: argparse.ArgumentParser, *, connect_required: bool = False, connect_help: str | None = None,
    listen_help: str | None = None,
) -> None:
    """The Zenoh group: ``--zenoh-config``, ``--mode``, ``--listen``, ``--connect``, ``--[no-]multicast``.

    And ``--reconnect-max-s``, ``--insecure-listen``.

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
        help=listen_help or "endpoint to listen on, e.g. tcp/127.0.0.1:7447; repeatable. "
        "Default: a free port on 127.0.0.1 (loopback only), unless --zenoh-config sets one; "
        "a tcp/<ip>:0 port is picked free. The endpoints are printed. An endpoint beyond "
        "loopback (0.0.0.0, [::], a host address) is refused unless it is tls/... with mutual "
        "TLS and access control in --zenoh-config, or --insecure-listen is given",
    )
    group.add_argument(
        "--insecure-listen", action="store_true",
        help="listen beyond loopback without TLS and access control (plain tcp on 0.0.0.0, "
        "[::] or a host address): anyone who reaches the port joins the bus. Only on a closed, "
        "trusted network (LUBTWIN_ZENOH_INSECURE_LISTEN=true)",
    )
    group.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", required=connect_required,
        help=connect_help or "endpoint of a router or peer to connect to, e.g. "
        "tcp/127.0.0.1:7447; repeatable. In client mode give every router of the site: the "
        "client joins the first that answers and, if that router dies, the next (Zenoh's "
        "connect/endpoints; README, Routers per site)",
    )
    scouting = group.add_mutually_exclusive_group()
    scouting.add_argument(
        "--multicast", action="store_true",
        help="find peers by multicast scouting (off by default; LUBTWIN_ZENOH_MULTICAST_SCOUTING)",
    )
    scouting.add_argument(
        "--no-multicast", action="store_true",
        help="no multicast scouting (the default; overrides LUBTWIN_ZENOH_MULTICAST_SCOUTING=true)",
    )
    group.add_argument(
        "--reconnect-max-s", type=float, default=None, metavar="S",
        help="longest wait between tries to reach a lost router or peer (default 4; Zenoh's "
        "connect/retry/period_max_ms): how long a client whose routers are all gone may take "
        "to notice one is back",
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
    if args.multicast:
        changes["multicast_scouting"] = True
    if args.insecure_listen:
        changes["insecure_listen"] = True
    return ZenohSettings.model_validate({**base.model_dump(), **changes})


def joined_settings(args: argparse.Namespace, command: str) -> ZenohSettings:
    """``zenoh_settings`` with loopback listen endpoints by default, said on stdout.

    What ``api``, ``record`` and ``replay`` open their session with: ``ZenohSettings.listening``
    (a free port on 127.0.0.1 unless ``--listen`` or the config file say where), printed as
    ``lubtwin <command>: Zenoh peer listening on ..., connecting to ...``.
    """
    settings = zenoh_settings(args).listening()
    print(f"lubtwin {command}: {zenoh_endpoints(settings)}", flush=True)
    return settings


def zenoh_endpoints(zenoh: ZenohSettings) -> str:
    """What a process says of its Zenoh session: mode, listen and connect endpoints, scouting."""
    listen = zenoh.listen_endpoints()
    where = f"listening on {', '.join(listen)}" if listen else "listening on nothing"
    if zenoh.connect:
        where += f", connecting to {', '.join(zenoh.connect)}"
    if zenoh.multicast_scouting:
        where += ", multicast scouting on"
    return f"Zenoh {zenoh.mode} {where}"
