"""``lubtwin optimise``: the least grease that meets a line's targets (``services.tools.optimise``).

Searches every lubricator's settings over ``--hours`` of the line's traffic (from an empty
twin: the next service day) or a recorded ``--day`` (from the state the file starts with),
writes ``optimise.json``, ``front.png`` and ``settings.yaml`` (the proposal as a replay override
file) into ``--out`` and prints a summary. Nothing is applied to any unit.
"""

import argparse
import sys
from pathlib import Path

from schemas.loading import load_line, resolve_line_path
from schemas.optimise import OptimiseProgress
from services.cli.exits import fail
from services.tools.optimise import OptimiseError, OptimiseProblem, optimise
from services.tools.optimise.day import day_horizon
from services.tools.optimise.outputs import summary_table, write_outputs
from twin.line_model import LineModel


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``optimise`` on the CLI."""
    parser = subparsers.add_parser(
        "optimise",
        help="search the lubricators' settings for the least grease that meets the line's "
        "targets; write optimise.json, front.png, settings.yaml",
        description="The dosing optimiser (README 'Optimising dosing'): targets from the line "
        "config's optimise: block; every evaluation is a whole-line what-if run.",
    )
    parser.add_argument(
        "--config", required=True, metavar="LINE",
        help="line config: a file path or the name of a file in configs/lines/ (demo, seed000)",
    )
    horizon = parser.add_mutually_exclusive_group()
    horizon.add_argument(
        "--hours", type=float, default=None, metavar="H",
        help="hours of the line's traffic pattern from the next service day (default 24)",
    )
    horizon.add_argument(
        "--day", type=Path, default=None, metavar="FILE",
        help="a recorded day file (MCAP): its passages, from the state it starts with",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    parser.add_argument(
        "--jobs", type=int, default=2, metavar="N",
        help="worker processes (default 2; the result does not depend on it)",
    )
    parser.add_argument(
        "--max-rounds", type=int, default=16, metavar="N",
        help="round after which the descent stops, two what-if runs a round (default 16; "
        "the bounds, bisection and repair always finish)",
    )
    parser.add_argument("--no-figure", action="store_true", help="write no front.png")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    parser.set_defaults(run=command)


def command(args: argparse.Namespace) -> int:
    """``lubtwin optimise``: search, write the outputs, print the summary; the exit code."""
    try:
        config = load_line(resolve_line_path(args.config))
        line = LineModel(config)
    except ValueError as exc:
        return fail("optimise", f"cannot use --config {args.config!r}: {exc}")
    try:
        if args.day is not None:
            passages, state = day_horizon(args.day, line)
            problem = OptimiseProblem(config, state=state, hours=None, passages=passages,
                                      max_rounds=args.max_rounds)
        else:
            problem = OptimiseProblem(config, hours=24.0 if args.hours is None else args.hours,
                                      max_rounds=args.max_rounds)
        result = optimise(problem, jobs=args.jobs, progress=None if args.quiet else _progress)
    except OptimiseError as exc:
        return fail("optimise", exc)
    files = write_outputs(result, args.out, figure=not args.no_figure)
    print(f"lubtwin optimise: line {result.line}, {result.horizon.passages} passages "
          f"({result.horizon.source}, {result.horizon.days:g} days)")
    print(f"outputs in {args.out}/: " + ", ".join(f.name for f in files))
    print(summary_table(result))
    return 0


def _progress(p: OptimiseProgress) -> None:
    print(f"  [{p.stage}] round {p.round}, {p.runs_done} runs: {p.message}", file=sys.stderr)
