"""``lubtwin daemon`` says where it listens, and by default listens on loopback only.

A real daemon process: its printed endpoint is connected to from another session, and the
kernel's socket table (``/proc/net/tcp*``) shows every TCP socket it listens on."""

import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from services.bus.client import TwinClient
from services.bus.settings import ZenohSettings
from services.cli.daemon import zenoh_endpoints
from tests.services.zenoh_util import free_port

ROOT = Path(__file__).resolve().parents[3]
ENDPOINTS = re.compile(r"^lubtwin daemon: Zenoh (\w+) listening on (.*?)(, connecting to .*)?$")


@contextmanager
def daemon(tmp_path: Path, *options: str) -> Iterator[tuple[subprocess.Popen[str], list[str]]]:
    """A daemon process for the demo line; yields it and the endpoints it printed."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli.main", "daemon", "--config", "demo",
         "--state-dir", str(tmp_path / "state"), "--no-multicast", "--no-http", *options],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={k: v for k, v in os.environ.items() if not k.startswith("LUBTWIN_")},
    )
    try:
        assert proc.stdout is not None
        ready = proc.stdout.readline()
        assert "ready" in ready, (ready, proc.stderr.read() if proc.poll() is not None else "")
        said = ENDPOINTS.match(proc.stdout.readline().rstrip("\n"))
        assert said is not None
        yield proc, said[2].split(", ")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def listening_sockets(pid: int) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket the process listens on, from the kernel."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        if not Path(table).exists():
            continue
        for row in Path(table).read_text().splitlines()[1:]:
            cols = row.split()
            if cols[3] != "0A" or cols[9] not in inodes:  # 0A: LISTEN
                continue
            address, port = cols[1].split(":")
            raw = bytes.fromhex(address)
            if v6:
                words = [raw[i:i + 4][::-1] for i in range(0, 16, 4)]
                host = ":".join(b"".join(words).hex()[i:i + 4] for i in range(0, 32, 4))
            else:
                host = ".".join(str(b) for b in raw[::-1])
            found.add((host, int(port, 16)))
    return found


def test_a_default_daemon_listens_on_loopback_only_and_says_where(tmp_path: Path) -> None:
    with daemon(tmp_path) as (proc, endpoints):
        (endpoint,) = endpoints
        match = re.fullmatch(r"tcp/127\.0\.0\.1:(\d+)", endpoint)
        assert match is not None and int(match[1]) > 0, endpoint
        assert listening_sockets(proc.pid) == {("127.0.0.1", int(match[1]))}
        conf = ZenohSettings(connect=(endpoint,), multicast_scouting=False).zenoh_config()
        with zenoh.open(conf) as session:
            assert TwinClient(session, "demo").is_served(timeout_s=5.0)


def test_listen_overrides_and_a_zero_port_is_printed_as_the_port_used(tmp_path: Path) -> None:
    port = free_port()
    with daemon(tmp_path, "--listen", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0") as (
        proc, endpoints,
    ):
        assert endpoints[0] == f"tcp/127.0.0.1:{port}"
        picked = int(endpoints[1].rsplit(":", 1)[1])
        assert picked not in (0, port)
        assert listening_sockets(proc.pid) == {("127.0.0.1", port), ("127.0.0.1", picked)}
        conf = ZenohSettings(connect=(endpoints[1],), multicast_scouting=False).zenoh_config()
        with zenoh.open(conf) as session:
            assert TwinClient(session, "demo").is_served(timeout_s=5.0)


def test_a_config_file_that_sets_listen_endpoints_is_obeyed(tmp_path: Path) -> None:
    port = free_port()
    config = tmp_path / "zenoh.json5"
    config.write_text(f'{{ listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}\n')
    settings = ZenohSettings(config_file=config, multicast_scouting=False).listening()
    assert settings.listen == () and settings.listen_endpoints() == (f"tcp/127.0.0.1:{port}",)
    with daemon(tmp_path, "--zenoh-config", str(config)) as (proc, endpoints):
        assert endpoints == [f"tcp/127.0.0.1:{port}"]
        assert listening_sockets(proc.pid) == {("127.0.0.1", port)}


@pytest.mark.parametrize(("settings", "said"), [
    (ZenohSettings(mode="client", connect=("tcp/router:7447",)),
     "Zenoh client listening on nothing, connecting to tcp/router:7447"),
    (ZenohSettings(listen=("tcp/127.0.0.1:7447",)), "Zenoh peer listening on tcp/127.0.0.1:7447"),
])
def test_what_the_daemon_says_of_its_session(settings: ZenohSettings, said: str) -> None:
    assert settings.listening().listen == settings.listen
    assert zenoh_endpoints(settings.listening()) == said


def test_a_missing_zenoh_config_file_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    from services.cli.main import main

    missing = tmp_path / "nowhere.json5"
    code = main(["daemon", "--config", "demo", "--zenoh-config", str(missing), "--no-http",
                 "--state-dir", str(tmp_path / "state")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(f"lubtwin daemon: error: Zenoh config {missing}:")
    assert "Traceback" not in err
