"""A Zenoh router in its own process, for fault tests (``zenohd`` is not installable here).

    python -m tests.services.faults.router tcp/127.0.0.1:PORT

Opens zenoh in ``router`` mode listening on the endpoint (multicast scouting off), prints
``ready`` once listening and runs until SIGTERM/SIGINT or its stdin closes.
"""

import json
import signal
import sys
import threading

import zenoh


def main(endpoint: str) -> None:
    """Route on ``endpoint`` until told to stop."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    with zenoh.open(config):
        print("ready", flush=True)
        stop.wait()


if __name__ == "__main__":
    main(sys.argv[1])
