"""The ``lubtwin`` command line: one subcommand per service (``simulate``, ``daemon``).

One module per subcommand; each provides ``add_parser(subparsers)``, which registers its
arguments and sets ``run`` to a function ``(args) -> exit code``; a new subcommand is one
more name in ``SUBCOMMANDS``. Domain errors (a bad config, an impossible
request) are printed as one clear message with exit code 2, never as a traceback.
"""

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from schemas.loading import ConfigError
from services.cli.exits import fail
from services.core.version import package_version
from services.tools.simulate.plan import SimulationError
from twin.model import TwinError

SUBCOMMANDS: tuple[str, ...] = (
    "demo", "simulate", "daemon", "api", "traffic", "record", "replay", "state", "gateway",
    "log", "secure", "measurements", "calibrate", "optimise", "router", "network",
)
"""Every subcommand, in the order ``--help`` lists them: ``services.cli.<name>`` registers it.

A command line naming one imports only that module (``lubtwin replay`` does not load the
API, the calibrator's scipy and emcee, ...: a second or two of every start, and of every
worker process of a parallel replay, which imports its parent's main module again)."""

DOMAIN_ERRORS = (ConfigError, TwinError, SimulationError)
"""Errors that say what was wrong with the input: reported without a traceback."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Build the argument parser with every subcommand registered (``only``: just that one)."""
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
    for name in SUBCOMMANDS if only is None else (only,):
        importlib.import_module(f"services.cli.{name}").add_parser(subparsers)
    return parser


def _command(argv: Sequence[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is not an option), if it is one."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in SUBCOMMANDS else None


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``lubtwin`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    given = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command(given))  # no known command: all of them, for the help
    args = parser.parse_args(given)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        code: int = args.run(args)
    except DOMAIN_ERRORS as exc:
        return fail(args.command, exc)
    return code


if __name__ == "__main__":
    sys.exit(main())
