"""Loopback ports for in-process Zenoh endpoints, tests and benchmarks."""

import socket


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (Zenoh cannot report a port bound as ``:0``)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
