"""The command line's shared pieces: subcommands, Zenoh options, signals."""

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """Every subcommand's parser, by its name, nested ones as ``state verify``."""
    found: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found[name] = sub
                found.update({f"{name} {k}": v for k, v in _subparsers(sub).items()})
    return found


def test_every_option_of_every_subcommand_has_help() -> None:
    parser = build_parser()
    parsers = {"lubtwin": parser, **_subparsers(parser)}
    assert {"daemon", "demo", "replay", "record", "api"} <= set(parsers)
    missing = [
        f"{name}: {'/'.join(action.option_strings)}"
        for name, sub in parsers.items() for action in sub._actions
        if action.option_strings and action.help in (None, "", argparse.SUPPRESS)
        and not isinstance(action, argparse._HelpAction)
    ]
    assert not missing, "options without help:\n" + "\n".join(missing)
    # positional arguments say what they are too
    bare = [
        f"{name}: {action.dest}" for name, sub in parsers.items() for action in sub._actions
        if not action.option_strings and not isinstance(action, argparse._SubParsersAction)
        and not action.help
    ]
    assert not bare, "arguments without help:\n" + "\n".join(bare)


def test_log_dir_help_states_the_settings_default(tmp_path: Path) -> None:
    from services.cli.daemon import settings_from_args

    daemon = _subparsers(build_parser())["daemon"]
    (log_dir,) = [a for a in daemon._actions if "--log-dir" in a.option_strings]
    args = build_parser().parse_args(["daemon", "--config", "demo", "--state-dir", str(tmp_path)])
    assert settings_from_args(args).mcap_dir == tmp_path / "mcap"
    assert log_dir.help is not None and "<state-dir>/mcap" in log_dir.help


def test_a_command_line_imports_only_its_own_command() -> None:
    # every worker of a parallel replay imports its parent's main module again: the API,
    # fastapi and the calibrator's emcee cost it over a second each time (issue 18)
    probe = (
        "import sys\n"
        "from services.cli.main import main\n"
        "try:\n    main(['replay', '--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('services.api', 'services.cli.api', 'services.cli.calibrate',"
        " 'fastapi', 'emcee') if m in sys.modules))\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          check=True, cwd=Path(__file__).resolve().parents[3])
    assert done.stdout.strip().splitlines()[-1] == "[]"
    assert "--offline" in done.stdout  # the replay command's own help


def test_version_prints_the_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    from services.core.version import package_version

    with pytest.raises(SystemExit) as stopped:
        build_parser().parse_args(["--version"])
    assert stopped.value.code == 0
    version = package_version("lubtwin")
    assert version != "unknown"
    assert capsys.readouterr().out.strip() == f"lubtwin {version}"
