"""``lubtwin optimise``: the files it writes and what it prints; a day file as the horizon."""

from pathlib import Path

import pytest
import yaml

from schemas.loading import load_line
from schemas.optimise import OptimiseResult
from services.cli.main import main
from services.tools.optimise.day import day_horizon
from services.tools.optimise.outputs import front_figure
from services.tools.optimise.problem import OptimiseError
from services.tools.replay.overrides import load_overrides
from tests.services.tools.test_optimise import make_config
from twin.line_model import LineModel

DAY_FILE = Path(__file__).resolve().parents[3] / "configs" / "days" / "demo-2026-12-14.mcap"


def test_the_cli_writes_the_result_the_figure_and_a_settings_fragment(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config_file = tmp_path / "small.yaml"
    config_file.write_text(yaml.safe_dump(make_config().model_dump(mode="json")), "utf-8")
    out = tmp_path / "out"
    code = main(["optimise", "--config", str(config_file), "--hours", "24", "--out", str(out),
                 "--jobs", "1", "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    result = OptimiseResult.model_validate_json((out / "optimise.json").read_text("utf-8"))
    assert (out / "front.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the fragment is a replay override file of exactly the proposal's changes
    line = LineModel(load_line(config_file))
    overrides = load_overrides(out / "settings.yaml", line)
    changed = {lub.id: lub for lub in result.lubricators if lub.change is not None}
    assert set(overrides) == set(changed) and changed
    for lub_id, settings in overrides.items():
        assert settings.controller == changed[lub_id].proposed.controller
        assert settings.enabled == changed[lub_id].proposed.enabled
    assert "feasible targets met" in printed and "T1/C3 [no_lubricator]" in printed
    assert "front (no evaluated set has less grease and more coverage)" in printed
    assert f"{result.proposed.grease_g_per_day:.1f}" in printed
    # the figure: every evaluated set within the grease axis (today's 3x1 is the most but one)
    ax = front_figure(result).axes[0]
    assert len(ax.collections[0].get_offsets()) == len(result.evaluated)
    assert ax.get_xlim()[1] >= max(p.grease_g_per_day for p in result.evaluated)
    assert "1 day)" in ax.get_title()


def test_the_cli_says_what_was_wrong(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["optimise", "--config", "no-such-line", "--out", str(tmp_path)]) == 2
    assert "cannot use --config 'no-such-line'" in capsys.readouterr().err
    assert main(["optimise", "--config", "demo", "--hours", "0", "--out", str(tmp_path)]) == 2
    assert "hours 0.0: expected a horizon" in capsys.readouterr().err
    assert main(["optimise", "--config", "demo", "--day", str(tmp_path / "none.mcap"),
                 "--out", str(tmp_path)]) == 2
    assert "no day file" in capsys.readouterr().err


def test_a_day_file_gives_its_passages_and_its_start_state() -> None:
    line = LineModel(load_line("demo"))
    passages, state = day_horizon(DAY_FILE, line)
    assert len(passages) > 300 and {p.track for p in passages} == {"T1", "T2"}
    assert all(a.exit_time_ns <= b.exit_time_ns for a, b in zip(passages, passages[1:], strict=False))
    assert state.snapshot
    with pytest.raises(OptimiseError, match="does not fit line 'small'"):
        day_horizon(DAY_FILE, LineModel(make_config()))
