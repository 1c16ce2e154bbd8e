"""A network day offline on one core and on two: wall time, speed-up, passages/s, memory.

Generates (or takes, ``--network DIR``) the network of ``lubtwin network generate`` (40 lines,
about 2,000 km of double track) and its day (``lubtwin network day``: about 20,000
passages, one day file per line), then runs ``lubtwin replay DIR/days/DATE --offline --jobs
N --out OUT`` as a fresh process for every ``N`` of ``--jobs`` (default 1 and 2) and prints:

- wall time from process start to exit (imports, worker start-up and warm-up, the replays,
  every line's ``state.npz``/``snapshot.npz``/``summary.json``), the speed-up over one job,
  passages per second;
- CPU time: the lines' replays in their workers (``process_time``) and the whole process
  tree's (``RUSAGE_CHILDREN``) — on a machine shared with other work the wall time says
  more about the neighbours than about the code, the CPU time less;
- peak RSS per worker, and the state's bytes per km of track (the float64 arrays of every
  rail's state at the end of the day, ``state_bytes``) — the sizing figure;
- whether every line's end-state digest and the totals are the same for every ``N``.

Targets (issue 18): within 60 s with ``--jobs 2`` and a speed-up of at least 1.7x on this
2-core machine. The load average is printed before and after; a busy machine is named.

Run: ``.venv/bin/python benchmarks/network.py [--network DIR] [--jobs 1 2]``.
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
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DATE = "2026-12-14"
TARGET_WALL_S = 60.0
TARGET_SPEEDUP = 1.7


def lubtwin(*args: str) -> subprocess.CompletedProcess[str]:
    """Run ``lubtwin`` as a fresh process; exit on failure."""
    done = subprocess.run([sys.executable, "-m", "services.cli.main", *args], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        sys.exit(f"lubtwin {args[0]} failed ({done.returncode}): {done.stderr}")
    return done


def prepare(network: Path, seed: int) -> Path:
    """The network and its day, made if missing; the day's folder."""
    if not (network / "network.yaml").exists():
        lubtwin("network", "generate", "--seed", str(seed), "--out", str(network))
    days = network / "days" / DATE
    if not any(days.glob("*.mcap")):
        started = time.perf_counter()
        lubtwin("network", "day", "--network", str(network), "--date", DATE, "--seed", str(seed))
        print(f"network day generated in {time.perf_counter() - started:.1f} s")
    return days


def replay(days: Path, jobs: int, keep: Path | None = None) -> dict[str, Any]:
    """One ``lubtwin replay --offline`` process; its report and the figures around it."""
    with tempfile.TemporaryDirectory() as tmp:
        if keep is not None:
            tmp = str(keep / f"jobs-{jobs}")
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.perf_counter()
        lubtwin("replay", str(days), "--offline", "--jobs", str(jobs), "--out", tmp)
        wall = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        report: dict[str, Any] = json.loads((Path(tmp) / "network.json").read_text("utf-8"))
    report["process_wall_s"] = wall
    report["tree_cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return report


def main() -> int:
    """Print the figures; exit 1 if a target is missed or the results differ."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--network", type=Path, default=None, metavar="DIR",
                        help="a network directory (made there if missing; default a temp dir)")
    parser.add_argument("--seed", type=int, default=18)
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR",
                        help="keep each run's outputs (network.json) in DIR/jobs-N/")
    parser.add_argument("--jobs", type=int, nargs="+", default=[2, 1],
                        help="job counts to run, in this order (default 2 1; 1 is the reference)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        days = prepare(args.network or Path(tmp) / "network", args.seed)
        load = os.getloadavg()
        cores = os.cpu_count() or 1
        print(f"machine: {cores} cores, load average {load[0]:.1f} (1 min) before the runs")
        runs = {jobs: replay(days, jobs, args.keep) for jobs in args.jobs}
        load_after = os.getloadavg()[0]
    first = runs[1] if 1 in runs else runs[args.jobs[0]]  # the reference: one job
    totals = first["totals"]
    km = totals["track_km"]
    print(f"network day: {len(first['lines'])} lines, {km:.0f} km of track, "
          f"{int(totals['passages'])} passages, {int(totals['inputs'])} inputs")
    ok = True
    for jobs, run in runs.items():
        timing = run["timing"]
        rss = timing["peak_rss_kib"]
        speedup = first["process_wall_s"] / run["process_wall_s"]
        print(f"--jobs {jobs}: wall {run['process_wall_s']:.1f} s from process start "
              f"(replay {timing['wall_s']:.1f} s), {totals['passages'] / run['process_wall_s']:,.0f} "
              f"passages/s, speed-up {speedup:.2f}x; CPU: lines {timing['cpu_s']:.1f} s, "
              f"this process's children {run['tree_cpu_s']:.1f} s (not the pool's workers); "
              "peak RSS per worker "
              + ", ".join(f"{kib / 1024:.0f} MiB" for kib in rss.values()))
        same = ({k: v["digest"] for k, v in run["lines"].items()}
                == {k: v["digest"] for k, v in first["lines"].items()}
                and run["totals"] == first["totals"])
        print(f"  end-state digests and totals as the reference's: {'yes' if same else 'NO'}")
        per_worker: dict[str, float] = {}
        for name in run["lines"]:
            worker = str(timing["lines"][name]["worker"])
            per_worker[worker] = per_worker.get(worker, 0.0) + timing["lines"][name]["cpu_s"]
        if len(per_worker) > 1:
            # neighbours on a shared machine stretch wall time, much less CPU time: the
            # speed-up the work's split allows is total CPU over the busiest worker's
            print("  CPU per worker " + ", ".join(f"{v:.1f} s" for v in per_worker.values())
                  + f": CPU-bound speed-up {timing['cpu_s'] / max(per_worker.values()):.2f}x")
        lines_cpu = {name: timing["lines"][name]["cpu_s"] for name in sorted(run["lines"])}
        print("  CPU per line (s): " + ", ".join(f"{n} {c:.1f}" for n, c in lines_cpu.items()))
        ok &= same
        if jobs == 2:
            ok &= run["process_wall_s"] <= TARGET_WALL_S and speedup >= TARGET_SPEEDUP
    state = totals["state_bytes"]
    print(f"memory: end state {state / 2**20:.0f} MiB for {km:.0f} km of track = "
          f"{state / km / 1024:.0f} KiB per km of track ({state / km / 2000:.0f} bytes per rail-metre)")
    rss_max = max(max(r["timing"]["peak_rss_kib"].values()) for r in runs.values())
    print(f"  largest worker peak RSS {rss_max / 1024:.0f} MiB (it held one line at a time; "
          f"the longest is {max(v['track_km'] for v in first['lines'].values()):.0f} km of track)")
    print(f"load average {load_after:.1f} after the runs"
          + (f": the machine is busy (more than {cores} runnable), wall times are inflated; "
             "compare the CPU times" if max(load[0], load_after) > cores else ""))
    print(f"targets: --jobs 2 within {TARGET_WALL_S:.0f} s and >= {TARGET_SPEEDUP}x: "
          + ("met" if ok else "NOT met"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
