"""The contact estimator on curved segments only: every array as the dense estimator's, bit for bit."""

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from schemas.loading import load_line
from services.tools.network.generate import NetworkSettings, generate_network
from tests.services.demo_day import demo_line
from tests.twin.frozen_contact import frozen_estimate_contact
from twin.contact import PackedArray, PassageContact, estimate_contact
from twin.line_model import LineModel


@cache
def generated_line(root: Path) -> LineModel:
    """A generated network line: 1 m segments, curves of both hands, metro or EMU stock."""
    manifest = generate_network(
        root, seed=18, settings=NetworkSettings(lines=2, min_km=12.0, max_km=14.0, daemons=1)
    )
    return LineModel(load_line(root / manifest.lines[1].file))


@pytest.fixture(scope="module", params=["demo", "generated"])
def line(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> LineModel:
    if request.param == "demo":
        return demo_line()
    return generated_line(tmp_path_factory.mktemp("net") / "net")


def same(a: PassageContact, b: PassageContact) -> None:
    for rail in a.rails:
        ra, rb = a.rails[rail], b.rails[rail]
        for name in ("q_max_j", "area_mm2", "normal_force_n", "creepage"):
            x, y = getattr(ra, name), getattr(rb, name)
            assert x.shape == y.shape and x.tobytes() == y.tobytes(), (rail, name)
        for x, y in zip(ra.runs, rb.runs, strict=True):
            assert np.array_equal(x, y), rail
        assert ra.flange_wheels == rb.flange_wheels
        assert ra.packed_normal_force_n.bits.tobytes() == rb.packed_normal_force_n.bits.tobytes()
        assert ra.packed_creepage.values.tobytes() == rb.packed_creepage.values.tobytes()
        assert a.tread[rail].q_tor_j.tobytes() == b.tread[rail].q_tor_j.tobytes()
    assert a.speed.speed_m_s.tobytes() == b.speed.speed_m_s.tobytes()


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("scale", [1.0, 0.9, 1.18])
def test_every_array_is_the_dense_estimators(line: LineModel, reverse: bool, scale: float) -> None:
    for track, geometry in line.geometry.items():
        for consist in line.config.consists:
            args = (geometry, consist, line.params.contact)
            new = estimate_contact(*args, reverse=reverse, speed_scale=scale,
                                   top_of_rail=line.params.top_of_rail)
            old = frozen_estimate_contact(*args, reverse=reverse, speed_scale=scale,
                                          top_of_rail=line.params.top_of_rail)
            assert any(r.flange_wheels for r in new.rails.values()), track  # contact exists
            same(new, old)


def test_the_constant_area_model_too() -> None:
    line = demo_line()
    params = line.params.contact.model_copy(update={"contact_area_model": "constant"})
    geometry, consist = line.geometry["T1"], line.config.consists[0]
    same(estimate_contact(geometry, consist, params), frozen_estimate_contact(geometry, consist, params))


def test_packing_from_columns_is_packing_the_dense_array() -> None:
    rng = np.random.default_rng(7)
    dense = np.zeros((5, 40))
    columns = np.array([0, 1, 2, 9, 10, 30, 39])
    values = rng.normal(size=(5, columns.size))
    values[1, 2] = 0.0
    values[3, 4] = -0.0  # a -0.0 is kept as a value (its bits are not all zero)
    values[0, 0] = np.nan
    dense[:, columns] = values
    a, b = PackedArray.on_columns(5, 40, columns, values), PackedArray.pack(dense)
    assert a.shape == b.shape and a.bits.tobytes() == b.bits.tobytes()
    assert a.values.tobytes() == b.values.tobytes()
    assert a.unpack().tobytes() == dense.tobytes()
