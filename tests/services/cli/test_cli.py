"""The command line's shared pieces: subcommands, Zenoh options, signals."""

import os
import signal
import time

import pytest

from services.cli.main import build_parser
from services.cli.signals import stop_on_signals
from services.cli.zenoh_options import zenoh_settings


def test_every_subcommand_is_registered_and_runs_through_run() -> None:
    parser = build_parser()
    for argv in (
        ["demo"], ["simulate", "--config", "demo"], ["daemon", "--config", "demo"],
        ["api", "--config", "demo", "--connect", "tcp/127.0.0.1:7447"],
        ["traffic", "--config", "demo", "--date", "2026-12-14", "--out", "x.mcap"],
        ["record", "--out", "x"], ["replay", "x.mcap"],
    ):
        args = parser.parse_args(argv)
        assert args.command == argv[0] and callable(args.run)
        assert not hasattr(args, "handler")


def test_api_takes_the_shared_zenoh_options_and_needs_an_endpoint(
    capsys: pytest.CaptureFixture[str],
) -> None:
    parser = build_parser()
    args = parser.parse_args([
        "api", "--config", "demo", "--connect", "tcp/10.0.0.1:7447", "--connect",
        "tcp/10.0.0.2:7447", "--mode", "client", "--no-multicast", "--listen", "tcp/127.0.0.1:0",
    ])
    settings = zenoh_settings(args)
    assert settings.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447")
    assert settings.listen == ("tcp/127.0.0.1:0",)
    assert settings.mode == "client" and settings.multicast_scouting is False
    with pytest.raises(SystemExit):
        parser.parse_args(["api", "--config", "demo"])
    assert "--connect" in capsys.readouterr().err


def test_signals_set_the_stop_event_and_the_earlier_callbacks_come_back() -> None:
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with stop_on_signals() as stop:
        assert not stop.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        while not stop.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop.is_set()
        assert signal.getsignal(signal.SIGINT) is not before[1]
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
