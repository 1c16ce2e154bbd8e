"""Stopping a long-running subcommand on SIGINT or SIGTERM, the same way everywhere."""

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM inside the block; the earlier callbacks come back after.

    The subcommand's main loop waits on the event and then shuts down in order, instead of
    being interrupted wherever the signal lands. Must be entered on the main thread.
    """
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}
    try:
        yield stop
    finally:
        for sig, callback in previous.items():
            signal.signal(sig, callback)


def wait_until(stop: threading.Event, poll_s: float = 0.5) -> None:
    """Block until ``stop`` is set, waking every ``poll_s`` so signals are taken promptly."""
    while not stop.wait(poll_s):
        pass
