"""The dosing optimiser on the demo line: wall time, what-if runs, 1 job against 2.

Runs ``optimise`` on the demo line (all its 30 lubricators: 29 flange greasers and the
curve-4 top-of-rail unit), 24 h of its traffic pattern from an empty twin (the next service
day), with ``--jobs`` 2 and then 1 (unless ``--only-two``), and prints for each: wall time of
the search (including spawning and warming the workers), what-if runs evaluated (each a whole
horizon of 390 passages through the what-if engine), rounds, seconds per run, and the
proposal against today's settings. It checks that both give the same result (the result must
not depend on jobs) and prints the ratio of their wall times.

Target: <= 60 s with 2 jobs on the 2-core development machine. Exits non-zero if the two
results differ; the time is printed, not asserted (the machine is shared).

Run: ``.venv/bin/python benchmarks/optimise.py [--hours 24] [--only-two]``.
"""

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.loading import load_line  # noqa: E402
from schemas.optimise import OptimiseResult  # noqa: E402
from services.tools.optimise import OptimiseProblem, optimise  # noqa: E402

TARGET_WALL_S = 60.0


def run(hours: float, jobs: int) -> tuple[OptimiseResult, float]:
    """One optimisation; (result, wall time s)."""
    problem = OptimiseProblem(load_line("demo"), hours=hours)
    started = time.perf_counter()
    result = optimise(problem, jobs=jobs)
    return result, time.perf_counter() - started


def report(result: OptimiseResult, wall_s: float, jobs: int) -> None:
    """Print one run's figures."""
    t, p = result.today, result.proposed
    print(f"jobs {jobs}: {wall_s:.1f} s wall, {result.runs} what-if runs in {result.rounds} "
          f"rounds ({wall_s / max(1, result.runs):.2f} s per run), "
          f"{result.horizon.passages} passages per run")
    print(f"  grease {t.grease_g_per_day:.0f} -> {p.grease_g_per_day:.0f} g/day "
          f"({100 * (p.grease_g_per_day / t.grease_g_per_day - 1):+.1f} %), top of rail "
          f"{t.tor_product_g_per_day:.0f} -> {p.tor_product_g_per_day:.0f} g/day, feasible targets "
          f"met {t.targets_met}/{t.targets_feasible} -> {p.targets_met}/{p.targets_feasible}, "
          f"{len(result.infeasible)} infeasible")


def main() -> int:
    """Run the benchmark; 1 if 1 and 2 jobs disagree."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=24.0)
    parser.add_argument("--only-two", action="store_true", help="skip the one-job run")
    args = parser.parse_args()
    two, wall_two = run(args.hours, 2)
    report(two, wall_two, 2)
    print(f"  target <= {TARGET_WALL_S:.0f} s with 2 jobs: "
          f"{'met' if wall_two <= TARGET_WALL_S else 'MISSED'}")
    if args.only_two:
        return 0
    one, wall_one = run(args.hours, 1)
    report(one, wall_one, 1)
    same = one.model_dump(exclude={"elapsed_s"}) == two.model_dump(exclude={"elapsed_s"})
    print(f"1 job / 2 jobs wall time: {wall_one / wall_two:.2f}; results identical: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
