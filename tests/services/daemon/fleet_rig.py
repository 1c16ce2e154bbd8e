"""A small network and a fleet on loopback, for the fleet tests and ``benchmarks/fleet.py``.

``write_network`` makes ``n`` short double-track lines (``DIR/lines/*.yaml``, lubricators by
seed 000's placement rule, the thesis' "2x3" pulses controller) and a traffic day of each
(``DIR/days/<line>.mcap``, ``services.tools.traffic_day``). The processes are the real
``lubtwin`` subcommands: ``router`` (two, meshed), ``daemon --network DIR --share K/N`` in
client mode, ``api --network DIR`` in client mode.
"""

import datetime as dt
import os
import signal
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml
import zenoh

from schemas.loading import load_line
from services.tools.fleet_sender import NetworkReplay, replay_network
from services.tools.traffic_day import generate_day, write_traffic_day
from tests.services.zenoh_util import Collector, wait_for
from twin.line_model import LineModel

ROOT = Path(__file__).resolve().parents[3]
ENV = {k: v for k, v in os.environ.items() if not k.startswith("LUBTWIN_")}
DAY = dt.date(2026, 12, 14)
"""The service day of the generated traffic (in the past: no skew check refuses it)."""

CAR: dict[str, Any] = {
    "name": "A", "mass_t": 50.0, "length_m": 22.8, "bogie_centres_m": [3.6, 19.2],
    "bogie_wheelbase_m": 2.5, "axles_per_bogie": 2, "wheel_radius_m": 0.43,
}
"""A 50 t car on four axles (the twin tests' metro car)."""


def line_config(index: int, *, length_m: float, headway_min: float = 10.0,
                hours: tuple[str, str] = ("06:00", "07:30")) -> dict[str, Any]:
    """A double-track line ``L<index>``: two curves, a station at each end (synthetic)."""
    radius = 300.0 + 100.0 * (index % 4)
    return {
        "id": f"L{index:02d}",
        "name": f"Fleet test line {index}",
        "synthetic": "everything: a test network",
        "segment_length_m": 1.0,
        "consists": [{"id": "train", "max_speed_kmh": 80.0, "cars": [CAR, CAR, CAR]}],
        "tracks": [
            {"id": "T1", "length_m": length_m, "line_speed_kmh": 70.0,
             "curves": [
                 {"id": "C1", "start_m": 200.0, "end_m": 200.0 + 0.3 * length_m,
                  "radius_m": radius, "turns": "left", "cant_mm": 100, "transition_m": 30},
                 {"id": "C2", "start_m": 0.55 * length_m, "end_m": 0.8 * length_m,
                  "radius_m": 1500.0, "turns": "right", "cant_mm": 40, "transition_m": 30},
             ],
             "stations": [{"name": "A", "chainage_m": 30.0, "dwell_s": 30},
                          {"name": "B", "chainage_m": length_m - 30.0, "dwell_s": 30}]},
            {"id": "T2", "reverse_of": "T1"},
        ],
        "lubricator_placement": {
            "radius_below_m": 1000, "spacing_m": 500, "offset_m": 15,
            "controller": {"type": "pulses", "pulses": 2, "every_n_trains": 3,
                           "pulse_volume_cm3": 1.4, "grease_density_g_cm3": 0.9},
        },
        "traffic": {
            "time_zone": "UTC",
            "periods": [{"start": hours[0], "end": hours[1], "headway_min": headway_min}],
            "runs": [{"track": "T1", "direction": "forward", "consists": ["train"]},
                     {"track": "T2", "direction": "forward", "consists": ["train"],
                      "offset_min": headway_min / 2}],
        },
    }


def write_network(root: Path, n: int, *, km: tuple[float, float] = (1.0, 3.0),
                  headway_min: float = 10.0, hours: tuple[str, str] = ("06:00", "07:30"),
                  ) -> list[Path]:
    """``n`` lines of ``km`` (spread evenly) in ``root/lines``, a day each in ``root/days``."""
    (root / "lines").mkdir(parents=True, exist_ok=True)
    days = []
    for k in range(n):
        length = 1000.0 * (km[0] + (km[1] - km[0]) * k / max(1, n - 1))
        config = line_config(k + 1, length_m=round(length, -2), headway_min=headway_min,
                             hours=hours)
        path = root / "lines" / f"{config['id']}.yaml"
        path.write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
        line = LineModel(load_line(path))
        traffic = generate_day(line, DAY, seed=k + 1)
        days.append(write_traffic_day(traffic, root / "days" / f"{line.id}.mcap"))
    return days


def lubtwin(*args: str, ready: str = " ready") -> subprocess.Popen[str]:
    """A ``lubtwin`` subcommand as a process, once a stdout line says ``ready`` (3 lines at most)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli.main", *args], cwd=ROOT, env=ENV,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    assert proc.stdout is not None
    said = [proc.stdout.readline()]
    while ready not in said[-1] and said[-1] and len(said) < 3:
        said.append(proc.stdout.readline())
    if ready not in said[-1]:
        proc.kill()
        _, err = proc.communicate(timeout=30)
        raise AssertionError(f"lubtwin {' '.join(args)} did not start: {said!r} {err[-2000:]}")
    # read its output from now on: a long run's logs would fill the pipe and block the process
    _DRAINS[proc.pid] = [_drain(proc.stdout), _drain(proc.stderr)]
    return proc


_DRAINS: dict[int, list[tuple[threading.Thread, deque[str]]]] = {}
"""Per started process (pid): the threads reading its stdout and stderr, and their tails."""
DRAIN_LINES = 200
"""Lines of a process's stdout and stderr kept (the tail ``stop`` returns)."""


def _drain(stream: Any) -> tuple[threading.Thread, deque[str]]:
    tail: deque[str] = deque(maxlen=DRAIN_LINES)
    thread = threading.Thread(target=lambda: tail.extend(stream), daemon=True)
    thread.start()
    return thread, tail


def stop(proc: subprocess.Popen[str]) -> str:
    """SIGTERM (SIGKILL after 30 s) and wait; the tail of its stderr."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    drains = _DRAINS.pop(proc.pid, None)
    if drains is None:
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate(timeout=30)
        return err
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=30)
    for thread, _ in drains:
        thread.join(timeout=10)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()
    return "".join(drains[1][1])


@contextmanager
def processes() -> Iterator[list[subprocess.Popen[str]]]:
    """A list to put started processes in; each stopped (last first) on the way out.

    On a failure the tail of each one's stderr is printed (pytest shows it with the failure).
    """
    started: list[subprocess.Popen[str]] = []
    failed = False
    try:
        yield started
    except BaseException:
        failed = True
        raise
    finally:
        for proc in reversed(started):
            tail = stop(proc)
            if failed:
                print(f"--- {proc.args!s} (exit {proc.returncode}), "
                      f"stderr tail:\n{tail}")


def router(port: int, *mesh: int) -> list[str]:
    """``lubtwin router`` arguments: listen on ``port``, connect to the ``mesh`` ports."""
    args = ["router", "--listen", f"tcp/127.0.0.1:{port}"]
    for other in mesh:
        args += ["--connect", f"tcp/127.0.0.1:{other}"]
    return args


def client(port: int) -> list[str]:
    """Zenoh arguments of a client of the router on ``port``."""
    return ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--reconnect-max-s", "0.5"]


def replay_killing(
    days: dict[str, Path], sender: zenoh.Session, acks: Collector, total: int,
    victim: subprocess.Popen[str], *, max_in_flight: int, what: str,
) -> NetworkReplay:
    """Replay ``days`` onto the bus; SIGKILL ``victim`` once a third of ``total`` is acked.

    The replay must finish after the loss (senders re-send what the lost process had not
    answered); ``what`` names the loss in the failure.
    """
    outcome: list[NetworkReplay] = []
    thread = threading.Thread(target=lambda: outcome.append(
        replay_network(days, sender, max_in_flight=max_in_flight, answer_timeout_s=30.0)))
    thread.start()
    wait_for(lambda: acks.count() >= total // 3, 60.0, "a third of the events acked")
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait(timeout=10)
    thread.join(timeout=120)
    assert not thread.is_alive(), f"the replay did not finish after {what}"
    (result,) = outcome
    return result
