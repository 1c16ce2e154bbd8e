"""The ``lubtwin`` command line: one subcommand per service (``simulate``, ``daemon``).

One module per subcommand; each provides ``add_parser(subparsers)``, which registers its
arguments and sets ``run`` to a function ``(args) -> exit code``; a new subcommand is one
more entry in ``SUBCOMMANDS``. Domain errors (a bad config, an impossible
request) are printed as one clear message with exit code 2, never as a traceback.
"""

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from schemas.loading import ConfigError
from services.api.service import package_version
from services.cli import (
    api,
    calibrate,
    daemon,
    demo,
    gateway,
    log,
    measurements,
    network,
    optimise,
    record,
    replay,
    router,
    secure,
    simulate,
    state,
    traffic,
)
from services.cli.exits import fail
from services.tools.simulate.plan import SimulationError
from twin.model import TwinError

SUBCOMMANDS: tuple[Callable[[Any], None], ...] = (
    demo.add_parser, simulate.add_parser, daemon.add_parser, api.add_parser,
    traffic.add_parser, record.add_parser, replay.add_parser, state.add_parser,
    gateway.add_parser, log.add_parser, secure.add_parser, measurements.add_parser,
    calibrate.add_parser, optimise.add_parser, router.add_parser, network.add_parser,
)
"""``add_parser`` of every subcommand, in the order ``--help`` lists them."""

DOMAIN_ERRORS = (ConfigError, TwinError, SimulationError)
"""Errors that say what was wrong with the input: reported without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="lubtwin", description="Digital twin of railway wheel-flange lubrication.",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="log more (-v info, -vv debug)",
    )
    parser.add_argument(
        "--version", action="version", version=f"lubtwin {package_version('lubtwin')}",
        help="print the package version (as the API's /version reports it) and exit",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add_parser in SUBCOMMANDS:
        add_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``lubtwin`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        code: int = args.run(args)
    except DOMAIN_ERRORS as exc:
        return fail(args.command, exc)
    return code


if __name__ == "__main__":
    sys.exit(main())
