"""``lubtwin calibrate`` on the demo line: one day, 50 readings, wall time on 1 and 2 workers.

Makes 50 synthetic gauge-face readings on the lubricators' walks of the bundled day from a
twin run with k_consume x 1.5 and s_wheel x 0.8 (``tests/services/tools/
test_calibrate_synthetic.py``, sigma 0.01, seed 1), then runs ``lubtwin calibrate`` in a fresh
process with the default parameter set for gauge-face readings (the five ``transport.*``)
from the line's defaults, with ``--jobs 2`` and ``--jobs 1``, and prints per campaign the
wall time from process start to exit, the model runs, the optimiser's steps, the 1/2-job
ratio, the CPU time of the process and its workers (on a machine other work shares, the
wall times say little; the CPU time does not depend on it), and whether both wrote the same
``calibration.json``.

Two campaigns: ``morning`` (readings 05:10-06:30, as a field team walks the curves before
the peak: each model run replays the day only up to the last reading) and ``day`` (readings
06:00-20:00, each run replays 15.5 h of the day). ``--params NAME,...`` fits those instead
of the default set (e.g. the two the truth moves,
``transport.k_consume_mg_per_j,transport.s_wheel``). Target (issue 13): <= 60 s on this
2-core machine with 2 workers. Exits non-zero if the two runs' ``calibration.json`` differ.

Run: ``.venv/bin/python benchmarks/calibrate.py [--campaign morning|day|both] [--params ...]``.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.services.tools.test_calibrate_synthetic import (  # noqa: E402
    DEMO_DAY,
    synthetic_campaign,
)

TRUTH = {"transport.k_consume_mg_per_j": 0.003 * 1.5, "transport.s_wheel": 0.75 * 0.8}
CAMPAIGNS = {
    "morning": [(5, 10), (5, 30), (5, 50), (6, 10), (6, 30)],
    "day": [(6, 0), (9, 30), (13, 0), (16, 30), (20, 0)],
}
TARGET_S = 60.0


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_cli(
    csv_path: Path, config_path: Path, out: Path, jobs: int, params: str | None,
    posterior: bool = True,
) -> tuple[float, float]:
    """Wall time and CPU time (its workers included) of one ``lubtwin calibrate`` process (s)."""
    cpu_before = _children_cpu_s()
    started = time.perf_counter()
    extra = ([] if params is None else ["--params", params]) + (
        [] if posterior else ["--no-posterior"])
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "calibrate", str(DEMO_DAY), "--measurements",
         str(csv_path), "--out", str(out), "--config", str(config_path), "--jobs", str(jobs),
         *extra],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )
    wall = time.perf_counter() - started
    if done.returncode != 0:
        sys.exit(f"calibrate failed ({done.returncode}): {done.stderr}")
    return wall, _children_cpu_s() - cpu_before


def bench(
    name: str, work: Path, params: str | None, posterior: bool = True,
    jobs_list: tuple[int, ...] = (2, 1),
) -> bool:
    """One campaign on 2 and 1 workers; prints its figures; True if both wrote the same JSON."""
    times = CAMPAIGNS[name]
    per_time = 50 // len(times)
    campaign = synthetic_campaign(work, TRUTH, times, per_time, 0.01, seed=1)
    runs = {
        jobs: run_cli(campaign.csv_path, campaign.config_path, work / f"out{jobs}", jobs, params,
                      posterior)
        for jobs in jobs_list
    }
    walls = {jobs: wall for jobs, (wall, _) in runs.items()}
    cpus = {jobs: cpu for jobs, (_, cpu) in runs.items()}
    texts = {jobs: (work / f"out{jobs}" / "calibration.json").read_text() for jobs in walls}
    first = jobs_list[0]
    document = json.loads(texts[first])
    meta = document["meta"]
    load = os.getloadavg()[0]
    print(f"campaign {name}: {meta['readings']} readings at {len(times)} times, "
          f"{len(document['parameters'])} parameters (load average {load:.1f} on "
          f"{os.cpu_count()} cores: other work shares them)")
    for jobs in jobs_list:
        target = (f" (target <= {TARGET_S:.0f} s: {'met' if walls[jobs] <= TARGET_S else 'NOT met'})"
                  if jobs == 2 else "")
        print(f"  wall, {jobs} worker(s): {walls[jobs]:.1f} s{target}; CPU time (process and "
              f"workers) {cpus[jobs]:.1f} s")
    if 1 in walls and 2 in walls:
        print(f"  ratio 1/2 workers {walls[1] / walls[2]:.2f}")
    print(f"  model runs {meta['optimiser']['model_runs']}, optimiser nfev "
          f"{meta['optimiser']['nfev']}, njev {meta['optimiser']['njev']}: "
          f"{meta['optimiser']['message']}")
    for label in ("before", "after"):
        r = document["residuals"][label]
        print(f"  RMS {label}: {r['rms']:.4f} (normalised {r['rms_normalised']:.2f})")
    posterior = meta["posterior"]
    if posterior is not None:
        print(f"  posterior: {posterior['model_runs']} model runs in {posterior['rounds']} rounds, "
              f"validated {posterior['validated']} (importance share "
              f"{posterior['importance_share']}, best draw {posterior['best_draw_rms_normalised']} "
              f"sigma RMS); value = median, [low, high] = "
              f"{posterior['interval']}")
    defaults = meta["start"]
    for pname, p in document["parameters"].items():
        std = "not identifiable" if p["std"] is None else f"± {p['std']:.3g}"
        truth = TRUTH.get(pname, defaults[pname])
        held = p["low"] is not None and p["low"] <= truth <= p["high"]
        interval = "" if p["low"] is None else f" [{p['low']:.5g}, {p['high']:.5g}]"
        ls = meta["least_squares"][pname]
        ls_std = "" if ls["std"] is None else f" ± {ls['std']:.2g}"
        print(f"  {pname}: {p['value']:.5g} {std}{interval} (truth {truth:.5g}: "
              f"{'inside' if held else 'OUTSIDE'}; least squares {ls['value']:.5g}{ls_std})")
    if len(texts) < 2:
        return True
    same = len(set(texts.values())) == 1
    print(f"  calibration.json identical for {' and '.join(map(str, jobs_list))} workers: {same}")
    return same


def main() -> int:
    """Run the chosen campaigns; exit 1 if a 1-worker run differs from its 2-worker run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campaign", choices=(*CAMPAIGNS, "both"), default="both")
    parser.add_argument("--params", default=None, help="NAME,... to fit (default: the default set)")
    parser.add_argument("--no-posterior", action="store_true",
                        help="least squares only (the Jacobian's std), as before the posterior")
    parser.add_argument("--jobs", default="2,1", help="worker counts to run, e.g. 2 (default 2,1)")
    args = parser.parse_args()
    names = list(CAMPAIGNS) if args.campaign == "both" else [args.campaign]
    ok = True
    for name in names:
        with tempfile.TemporaryDirectory(prefix=f"calibrate-{name}-") as work:
            ok = bench(name, Path(work), args.params, not args.no_posterior,
                       tuple(int(j) for j in args.jobs.split(","))) and ok
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
