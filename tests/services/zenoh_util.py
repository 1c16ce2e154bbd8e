"""Helpers for tests with real Zenoh sessions on loopback (multicast off, explicit ports)."""

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from services.bus.ports import free_loopback_port
from services.bus.settings import ZenohSettings

free_port = free_loopback_port


def listen_settings(port: int) -> ZenohSettings:
    """The daemon side: listen on the port, no multicast."""
    return ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)


def client_config(port: int) -> zenoh.Config:
    """A peer that connects to the daemon's port, no multicast."""
    return ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False).zenoh_config()


@dataclass
class Collector:
    """Samples received on a key expression, thread-safe."""

    samples: list[tuple[str, bytes, bytes | None]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), attachment))

    def json(self) -> list[Any]:
        with self.lock:
            return [json.loads(p) for _, p, _ in self.samples]

    def count(self) -> int:
        with self.lock:
            return len(self.samples)


def wait_for(condition: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
    """Poll until ``condition()`` holds; fail the test with ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
