"""The daemon process's freeze of its start's objects (``services.daemon.collector``).

Run in a fresh interpreter: the freeze is process-wide, and this test process must keep
its own collector.
"""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]

CHECK = """
import gc, weakref
from services.daemon.collector import freeze_start_objects

class Node:
    pass

def cycle():
    a, b = Node(), Node()
    a.other, b.other = b, a
    return weakref.ref(a)

before = cycle()          # garbage from the start: collected by the freeze's own collect
frozen = freeze_start_objects()
assert before() is None, "the start's garbage cycle survived the freeze"
assert frozen > 1000 and gc.get_freeze_count() == frozen, frozen
after = cycle()           # a cycle made after the freeze: the collector still frees it
gc.collect()
assert after() is None, "a cycle made after the freeze was not collected"
print("ok", frozen)
"""


def test_the_freeze_collects_first_keeps_the_rest_and_later_cycles_are_still_collected() -> None:
    done = subprocess.run([sys.executable, "-c", CHECK], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("ok ")

