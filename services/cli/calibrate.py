"""``lubtwin calibrate``: fit the line's parameters to field readings (``services.tools.calibrate``).

Writes ``calibration.json``, ``parameters.yaml`` and ``measured_vs_predicted.png`` to
``--out`` and prints each parameter with its interval and the residuals before and after.
A bad readings file, day file, config or parameter name is one line on stderr, exit 2.
"""

import argparse
import os
from pathlib import Path
from typing import Any

from schemas.loading import ConfigError, load_line, resolve_line_path
from services.cli.exits import fail
from services.tools.calibrate.fit import LOSSES, CalibrationError
from services.tools.calibrate.readings import ReadingsError
from services.tools.calibrate.run import calibrate
from services.tools.calibrate.space import FITTABLE, ParameterError
from services.tools.replay.day import ReplayError

POOR_FIT = 3.0
"""RMS of the normalised residuals after the fit above which the report warns (-)."""


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``calibrate``."""
    parser = subparsers.add_parser(
        "calibrate",
        help="fit the line's model parameters to field readings over recorded days",
        description="Replay recorded day files through the twin with trial parameter sets and "
        "fit the parameters to the readings of --measurements (robust least squares on "
        "(measured - predicted) / sigma), with a standard deviation and a 95 % interval for "
        "each. Writes calibration.json, parameters.yaml (a fragment for the line config) and "
        "measured_vs_predicted.png to --out.",
    )
    parser.add_argument("days", nargs="+", type=Path, metavar="DAYFILE",
                        help="recorded day files (.mcap), as lubtwin replay reads them")
    parser.add_argument("--measurements", required=True, type=Path, metavar="FILE",
                        help="readings, CSV or Parquet: time,track,rail,chainage_m,interface,"
                        "mu,sigma,instrument (time ISO 8601 with its UTC offset)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="where to write calibration.json, parameters.yaml and the figure")
    parser.add_argument(
        "--params", default=None, metavar="NAME,...",
        help="parameters to fit, dotted as in the line config (default: those of the "
        f"interfaces the readings are of); one or more of {', '.join(FITTABLE)}",
    )
    parser.add_argument("--config", default=None, metavar="LINE",
                        help="run on this line config (a path or a name in configs/lines/) "
                        "instead of the first day file's; its parameters are the start values")
    parser.add_argument("--loss", choices=LOSSES, default="soft_l1",
                        help="robust loss on the normalised residuals (default soft_l1)")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), metavar="N",
                        help="worker processes for the model runs (default: up to 2 cores; "
                        "the result does not depend on it)")
    parser.add_argument("--max-nfev", type=int, default=None, metavar="N",
                        help="at most this many optimiser steps (default scipy's, 100 per parameter)")
    parser.add_argument(
        "--no-posterior", dest="posterior", action="store_false",
        help="report the least-squares optimum and its Jacobian std instead of sampling the "
        "posterior (faster; the std can be far too small when parameters trade along a "
        "curved valley, docs/model.md §9)",
    )
    parser.add_argument(
        "--posterior-runs", type=int, default=None, metavar="N",
        help="at most this many model runs for the posterior (default 32 per fitted parameter)",
    )
    parser.set_defaults(run=command)


def command(args: argparse.Namespace) -> int:
    """``lubtwin calibrate``."""
    if args.jobs < 1:
        return fail("calibrate", f"--jobs {args.jobs}: expected 1 or more worker processes")
    if args.posterior_runs is not None and args.posterior_runs < 1:
        return fail("calibrate", f"--posterior-runs {args.posterior_runs}: expected 1 or more "
                    "model runs (or --no-posterior)")
    try:
        config = None if args.config is None else load_line(resolve_line_path(args.config))
        run = calibrate(
            args.days, args.measurements, args.out, params=args.params, config=config,
            loss=args.loss, jobs=args.jobs, max_nfev=args.max_nfev, posterior=args.posterior,
            posterior_runs=args.posterior_runs,
        )
    except (ReadingsError, ParameterError, CalibrationError, ReplayError, ConfigError, OSError) as exc:
        return fail("calibrate", exc)
    _report(run.document, run.elapsed_s)
    for path in run.paths:
        print(f"  wrote {path}")
    return 0


def _report(document: dict[str, Any], elapsed_s: float) -> None:
    meta = document["meta"]
    print(f"lubtwin calibrate: {meta['readings']} readings over {', '.join(meta['days'])}; "
          f"{meta['optimiser']['model_runs']} model runs in {elapsed_s:.1f} s "
          f"({meta['optimiser']['message']})")
    posterior = meta["posterior"]
    if posterior is not None:
        print(f"  posterior median ± std [{posterior['interval']}], {posterior['model_runs']} "
              f"model runs in {posterior['rounds']} rounds:")
    for name, p in document["parameters"].items():
        start = meta["start"][name]
        if p["std"] is None:
            print(f"  {name:34s} {p['value']:.6g} (from {start:.6g}): NOT IDENTIFIABLE "
                  "from these readings")
        else:
            print(f"  {name:34s} {p['value']:.6g} ± {p['std']:.2g} "
                  f"[{p['low']:.6g}, {p['high']:.6g}] (from {start:.6g})")
    if posterior is not None and not posterior["validated"]:
        print(f"  warning: the model runs at the posterior's draws did not confirm its "
              f"surrogate, or its best draw does not fit the readings (importance share "
              f"{posterior['importance_share']}, crowded edges "
              f"{posterior['crowded_edges'] or 'none'}, best draw "
              f"{posterior['best_draw_rms_normalised']} sigma RMS): the intervals are not to be trusted; "
              "allow more --posterior-runs")
    if meta["ill_conditioned"]:
        print(f"  warning: the fit is ill-conditioned (condition number "
              f"{meta['condition_number']}): the readings do not determine every parameter")
    for label in ("before", "after"):
        r = document["residuals"][label]
        print(f"  residuals {label:6s}: count {r['count']}, bias {r['bias']:+.4f}, RMS "
              f"{r['rms']:.4f}, RMS/sigma {r['rms_normalised']:.3f}")
    after = document["residuals"]["after"]["rms_normalised"]
    if after > POOR_FIT:
        print(f"  warning: after the fit the readings are still {after:.1f} sigma off (RMS): "
              "a local minimum, or readings the model cannot match; try fewer --params, or "
              "start values nearer the readings (--config)")
