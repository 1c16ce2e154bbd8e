"""The contact's flange forces are kept packed (``twin.contact.PackedArray``), exactly."""

import numpy as np
import pytest

from schemas.loading import load_line
from twin.contact import PackedArray
from twin.line_model import LineModel


def test_packing_gives_back_every_bit() -> None:
    rng = np.random.default_rng(18)
    dense = rng.normal(size=(7, 301))
    dense[rng.random(dense.shape) < 0.8] = 0.0
    dense[0, :4] = [-0.0, np.nan, np.inf, 5e-324]  # -0.0 is not +0.0; NaN and subnormals kept
    packed = PackedArray.pack(dense)
    back = packed.unpack()
    assert back.shape == dense.shape and back.dtype == np.float64
    assert back.view(np.uint64).tobytes() == dense.view(np.uint64).tobytes()
    assert np.signbit(back[0, 0])
    assert packed.values.size == int(np.count_nonzero(dense.view(np.uint64)))


@pytest.mark.parametrize("shape", [(0,), (3, 0), (1,), (2, 9)])
def test_packing_small_and_empty_shapes(shape: tuple[int, ...]) -> None:
    dense = np.arange(int(np.prod(shape)), dtype=np.float64).reshape(shape)
    assert np.array_equal(PackedArray.pack(dense).unpack(), dense)


def test_a_contacts_forces_give_its_q_max_and_take_a_fraction_of_the_dense_bytes() -> None:
    """q_max = N_f s_f dx (SPEC §2), bit for bit, from the unpacked forces."""
    line = LineModel(load_line("demo"))
    consist = line.config.consists[0].id
    contact = line.contact("T1", "forward", consist)
    dx = line.geometry["T1"].dx_m
    for rail in contact.rails.values():
        normal, creep = rail.normal_force_n, rail.creepage
        assert normal.shape == rail.q_max_j.shape
        assert np.array_equal(normal * creep * dx, rail.q_max_j)
        packed = rail.packed_normal_force_n
        assert packed.bits.nbytes + packed.values.nbytes < 0.5 * normal.nbytes
        assert rail.normal_force_n is not normal  # a new array each read: nobody shares it
