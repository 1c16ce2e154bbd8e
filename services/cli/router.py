"""``lubtwin router``: a Zenoh router in a process of its own, for hosts without ``zenohd``.

The deployment's routers are the official ``zenohd`` (``docker/compose.yaml``); this runs the
same Zenoh core (the ``eclipse-zenoh`` package the twin uses, ``zenoh.open`` in router mode)
where the binary is not installed: tests, benchmarks, a laptop. Daemons, API processes and
senders join it in client mode (``--mode client --connect``); routers mesh by connecting to
each other (``--connect`` the other's endpoint), and a client on any router reaches every
line of the mesh.

As every lubtwin process: loopback unless told (``--listen``, default a free port on
127.0.0.1), multicast scouting off, beyond loopback only TLS with mutual TLS and access control
(``--zenoh-config docker/zenoh/router-secure.json5``) or ``--insecure-listen``. Its admin
space (``@/...``: every session's id, locators and routes) is closed unless the config file
says otherwise, like ``docker/zenoh/router.json5``.
"""

import argparse
import json

import zenoh

from services.bus.settings import ZenohSettings
from services.cli.exits import fail
from services.cli.signals import stop_on_signals, wait_until
from services.cli.zenoh_options import add_zenoh_arguments, zenoh_endpoints, zenoh_settings


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``router``."""
    parser = subparsers.add_parser(
        "router",
        help="run a Zenoh router (where zenohd is not installed) for daemons and clients",
        description="Run a Zenoh router in this process. Daemons, API processes and senders "
        "connect to it in client mode; give --connect to mesh it with other routers.",
    )
    add_zenoh_arguments(parser, listen_help=(
        "endpoint to listen on; repeatable. Default: a free port on 127.0.0.1 (loopback "
        "only), unless --zenoh-config sets one; printed when the router is up"
    ), connect_help="endpoint of another router to mesh with, e.g. tcp/127.0.0.1:7448; repeatable")
    parser.set_defaults(run=command)


def router_settings(args: argparse.Namespace) -> ZenohSettings:
    """The router's Zenoh settings: router mode, endpoints a reader can be told."""
    if args.mode not in (None, "router"):
        raise ValueError(f"--mode {args.mode}: a router runs in router mode (omit --mode)")
    settings = zenoh_settings(args)
    return settings.model_copy(update={"mode": "router"}).listening()


def router_config(settings: ZenohSettings) -> zenoh.Config:
    """The Zenoh config of the router: its admin space closed unless the file opens it."""
    config = settings.zenoh_config()
    if settings.config_file is None:
        config.insert_json5("adminspace/permissions", json.dumps({"read": False, "write": False}))
    return config


def command(args: argparse.Namespace) -> int:
    """Route until SIGINT or SIGTERM."""
    try:
        settings = router_settings(args)
        config = router_config(settings)
    except ValueError as exc:  # ConfigError (a listen refused, a bad file) or --mode
        return fail("router", exc)
    with stop_on_signals() as stop:
        try:
            session = zenoh.open(config)
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own error type
            return fail("router", f"cannot start the router: {exc}")
        print(f"lubtwin router ready: {zenoh_endpoints(settings)} (zid {session.zid()})",
              flush=True)
        try:
            wait_until(stop)
        finally:
            session.close()  # type: ignore[no-untyped-call]
    print("lubtwin router stopped", flush=True)
    return 0
