"""Results do not depend on the segment length dx (issue 11 item 1; docs/transport.md).

The seed-000 scenario (5 g per flange-contact wheel) after its 5 trains and after 40, and the
demo line (thesis pulses onto the rail) after 30 trains, run at dx from 0.25 to 4 m (whole,
dyadic and odd lengths, so segment edges fall anywhere) and compared with the same run at
dx = 1 m, the seed's own resolution. Tolerances (docs/transport.md, "How far results move"):

- lubricated length and consumption of the line (and the issue's figure, the lubricated
  length of the seed line's first zone): 1 % for dx <= 2 m, 3 % up to 4 m. What is left is
  the transport's discretisation: friction and consumption are taken at a segment's entry
  while the wheel's load falls by ``s ** n`` across it (to 32 % over 4 m);
- mean published mu over a curve's outer rail: ``3 (mu_dry - mu_lub) max(dx, 1 m) / L`` (L
  the curve's length): the curve's two ends and its applicator are placed to within one
  segment (of the compared run or of the 1 m reference), each moving up to that much rail
  between dry and lubricated;
- grease on a curve's outer rail, for curves holding at least 1 g: 5 %.

Before the per-metre form the first zone's lubricated length was 94 / 185 / 360 m at dx
0.5 / 1 / 2 m; these tests fail on it by a factor of two.

A generated network's line (seed 18's n03, ``services/tools/network/generate.py``: rail
greasers, off-contact losses, 55-120 m transitions) after 30 trains at dx 0.5 and 2 m, within
the same tolerances. When the generator put its units 15 m into the curve, in the transition
where flange contact starts, 0, 50 or 100 % of a unit's 2 m applicator lay on contact segments
depending on dx and the line's consumption moved by 10 % (docs/transport.md, "Generated
lines"); ``test_generated_units_grease_rail_in_flange_contact`` checks the placement itself.
"""

import functools
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from schemas.line import LineConfig
from schemas.loading import load_line
from services.tools.network.generate import NetworkSettings, generate_network
from twin.controllers import controller_dispenses
from twin.events import Passage
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.summary import lubricated_length_m

DX_GRID = (0.25, 0.3, 0.5, 0.7, 1.3, 1.7, 2.0, 2.5, 3.3, 4.0)
SEED_FIRST_ZONE = ("T1", "left", "T1-C1-1")  # seed 000's first lubrication point, 650 m
GENERATED = "generated:n03"  # seed 18's line n03: the line the finding was made on
GENERATED_DX = (0.25, 0.5, 2.0, 4.0)


@functools.cache
def line_config(line_name: str) -> LineConfig:
    """A shipped line by name, or ``generated:<id>``: that line of seed 18's 40-line network."""
    if not line_name.startswith("generated:"):
        return load_line(line_name)
    with tempfile.TemporaryDirectory() as tmp:
        generate_network(Path(tmp) / "net", seed=18, settings=NetworkSettings(lines=40))
        return load_line(Path(tmp) / "net" / "lines" / f"{line_name.split(':')[1]}.yaml")


@dataclass(frozen=True)
class Figures:
    lubricated_m: float
    first_zone_lubricated_m: float | None
    consumed_g: float
    curve_length_m: dict[str, float]
    curve_mu: dict[str, float]
    curve_g: dict[str, float]


@functools.cache
def run(line_name: str, dx: float, trains: int) -> Figures:
    """``trains`` passages on the line's first track, dispenses from its controllers."""
    config = line_config(line_name)
    line = LineModel(config.model_copy(update={"segment_length_m": dx}))
    model = TwinModel(line)
    model.prime_train_counts()
    track = sorted(line.geometry)[0]
    consist = config.consists[0].id
    consumed = 0.0
    for number in range(trains):
        passage = Passage(
            event_id=f"p{number}", track=track, consist=consist, train_id=f"train{number}",
            entry_time_ns=number * 900_000_000_000, exit_time_ns=number * 900_000_000_000 + 1,
        )
        result = model.apply_passage(passage, controller_dispenses(model, passage))
        consumed += sum(float(r.consumed_mg.sum()) for r in result.rails.values())
    params = line.params.transport
    first_zone = None
    if line_name == "seed000":
        ztrack, zrail, lub = SEED_FIRST_ZONE
        (zone,) = [z for z in line.zones[(ztrack, zrail)] if z.lubricator == lub]
        first_zone = lubricated_length_m(
            model.mu_field(ztrack, zrail), params, dx, zone.first_segment, zone.end_segment
        )
    curves = line.curves(track)
    return Figures(
        lubricated_m=sum(lubricated_length_m(model.mu_field(track, r), params, dx) for r in RAILS),
        first_zone_lubricated_m=first_zone,
        consumed_g=consumed / 1000.0,
        curve_length_m={c.id: c.end_m - c.start_m for c in curves},
        curve_mu={
            c.id: float(np.mean(model.mu_field(track, c.outer_rail)[c.first_segment:c.end_segment]))
            for c in curves
        },
        curve_g={
            c.id: float(model.rail_mg(track, c.outer_rail)[c.first_segment:c.end_segment].sum())
            / 1000.0
            for c in curves
        },
    )


def totals_tolerance(dx: float) -> float:
    return 0.01 if dx <= 2.0 else 0.03


def assert_independent_of_dx(line_name: str, trains: int, dx: float) -> None:
    ref, got = run(line_name, 1.0, trains), run(line_name, dx, trains)
    rel = totals_tolerance(dx)
    assert got.lubricated_m == pytest.approx(ref.lubricated_m, rel=rel), "lubricated length"
    assert got.consumed_g == pytest.approx(ref.consumed_g, rel=rel), "consumption"
    if ref.first_zone_lubricated_m is not None:
        assert got.first_zone_lubricated_m == pytest.approx(
            ref.first_zone_lubricated_m, rel=rel, abs=max(dx, 1.0)
        ), "first zone's lubricated length"
    mu_span = 0.45 - 0.127
    for curve, length in ref.curve_length_m.items():
        bound = 3.0 * mu_span * max(dx, 1.0) / length
        assert abs(got.curve_mu[curve] - ref.curve_mu[curve]) <= bound, (
            f"{curve}: mean mu {got.curve_mu[curve]:.5f} at dx {dx} m, {ref.curve_mu[curve]:.5f} "
            f"at 1 m (bound {bound:.5f})"
        )
        if ref.curve_g[curve] >= 1.0:
            assert got.curve_g[curve] == pytest.approx(ref.curve_g[curve], rel=0.05), (
                f"{curve}: grease on rail"
            )


@pytest.mark.parametrize("dx", DX_GRID)
def test_seed_scenario_after_five_trains_does_not_depend_on_dx(dx: float) -> None:
    assert_independent_of_dx("seed000", 5, dx)


@pytest.mark.parametrize("dx", DX_GRID)
def test_seed_scenario_after_forty_trains_does_not_depend_on_dx(dx: float) -> None:
    assert_independent_of_dx("seed000", 40, dx)


@pytest.mark.parametrize("dx", DX_GRID)
def test_demo_line_after_thirty_trains_does_not_depend_on_dx(dx: float) -> None:
    assert_independent_of_dx("demo", 30, dx)


@pytest.mark.parametrize("dx", GENERATED_DX)
def test_generated_line_after_thirty_trains_does_not_depend_on_dx(dx: float) -> None:
    assert_independent_of_dx(GENERATED, 30, dx)


def test_the_issue_figures_at_one_metre_are_the_seed_model() -> None:
    """At dx = 1 m the scenario is the seed's (the issue's 185 m, unchanged by this work)."""
    assert run("seed000", 1.0, 5).first_zone_lubricated_m == 185.0
