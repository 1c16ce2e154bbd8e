"""``state.npz`` written at zlib level 1 reads back as ``np.savez_compressed``'s, bit for bit."""

import zipfile
from pathlib import Path

import numpy as np

from services.tools.replay.outputs import STATE_NPZ_LEVEL, save_npz_fast


def test_the_fast_npz_holds_the_arrays_of_numpys_own(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    rail = np.zeros(50_000)
    rail[rng.integers(0, rail.size, 900)] = rng.random(900)
    rail[7] = -0.0
    arrays = {"T1.chainage_m": np.arange(50_000) + 0.5, "T1.left.rail_mg": rail,
              "T1.left.mu": np.where(rail > 0, 0.12, 0.45), "flags": rail > 0.5,
              "meta": np.array('{"line": "x", "units": {"mu": "-"}}')}
    numpys, ours = tmp_path / "numpy.npz", tmp_path / "ours.npz"
    np.savez_compressed(numpys, allow_pickle=False, **arrays)
    save_npz_fast(ours, arrays)
    with np.load(numpys, allow_pickle=False) as a, np.load(ours, allow_pickle=False) as b:
        assert sorted(a.files) == sorted(b.files) == sorted(arrays)
        for name in a.files:
            assert (a[name].dtype, a[name].shape) == (b[name].dtype, b[name].shape)
            assert a[name].tobytes() == b[name].tobytes(), name
    with zipfile.ZipFile(ours) as archive:
        infos = archive.infolist()
        assert {i.filename for i in infos} == {f"{n}.npy" for n in arrays}
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in infos)
    assert STATE_NPZ_LEVEL == 1 and ours.stat().st_size < sum(a.nbytes for a in arrays.values())
