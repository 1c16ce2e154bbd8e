"""Golden outputs: the bundled demo day's offline replay, an override replay, a simulation and a
what-if answer, byte for byte as they were before the services layers were cut (issue 10).

A change that is meant to alter these outputs (physics, summary content) regenerates them in the
same commit: ``python -m tests.test_golden --write``. Anything else that changes a byte is a bug.
"""

import hashlib
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.loading import CONFIG_DIR, load_line
from services.cli.main import main

GOLDEN = Path(__file__).parent / "golden"
ROOT = Path(__file__).resolve().parent.parent
# Relative to the repository root, as a user types it: the summaries name the file they read.
DAY = (CONFIG_DIR / "days" / "demo-2026-12-14.mcap").relative_to(ROOT)
OVERRIDE = (
    "lubricators:\n"
    "  T1-C4-1: {controller: {type: pulses, pulses: 6, every_n_trains: 1}}\n"
    "  T2-C2-*: {enabled: false}\n"
)
WHATIF_REQUEST = {
    "horizon": {"type": "hours", "hours": 6},
    "overrides": {"T1-C4-1": {"every_n_trains": 1}, "T2-C3-1": {"enabled": False}},
    "include_fields": True,
}
# Wall-clock figures that legitimately differ between runs.
_ELAPSED = re.compile(rb'"elapsed_(?:s|ms)": [0-9.e+-]+')


def _normalised(data: bytes) -> bytes:
    """The bytes with wall-clock figures zeroed and the checkout's own path named ``<repo>``."""
    return _ELAPSED.sub(b'"elapsed": 0', data).replace(str(ROOT).encode(), b"<repo>")


def _digest(path: Path) -> str:
    """SHA-256 of a file's bytes; of an ``.npz``, of every array's name, dtype, shape and bytes
    (its zip headers carry a CRC of members that name the checkout's path)."""
    if path.suffix != ".npz":
        return hashlib.sha256(_normalised(path.read_bytes())).hexdigest()
    digest = hashlib.sha256()
    with np.load(path, allow_pickle=False) as npz:
        for name in sorted(npz.files):
            array = npz[name]
            if array.dtype.kind == "U":  # text (config paths): its width follows the path
                digest.update(f"{name}|U|{array.shape}|".encode())
                digest.update(_normalised(json.dumps(array.tolist()).encode()))
                continue
            digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
            digest.update(_normalised(np.ascontiguousarray(array).tobytes()))
    return digest.hexdigest()


def _whatif_answer(out: Path) -> Path:
    """The REST what-if on the state after the demo day, written as its JSON body."""
    from fastapi.testclient import TestClient

    from services.api import MemorySource, create_app
    from services.core.state_codec import restore_handler
    from twin.line_model import LineModel

    line = LineModel(load_line("demo"))
    snapshot = (out / "replay" / "snapshot.npz").read_bytes()
    source = MemorySource({"demo": restore_handler(line, snapshot)})
    with TestClient(create_app(source)) as client:
        response = client.post("/v1/lines/demo/whatif", json=WHATIF_REQUEST)
    assert response.status_code == 200, response.text
    path = out / "whatif" / "response.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(json.dumps(response.json(), indent=1, sort_keys=True).encode())
    return path


def produce(out: Path) -> dict[str, Path]:
    """Run every golden job into ``out``; return the files by their golden name."""
    override = out / "override.yaml"
    out.mkdir(parents=True, exist_ok=True)
    override.write_text(OVERRIDE, encoding="utf-8")
    jobs: list[list[str]] = [
        ["replay", str(DAY), "--offline", "--out", str(out / "replay"), "--no-figures"],
        ["replay", str(DAY), "--offline", "--out", str(out / "override"), "--no-figures",
         "--override", str(override)],
        ["simulate", "--config", "demo", "--trains", "20", "--out", str(out / "simulate")],
        ["simulate", "--config", "seed000", "--out", str(out / "simulate-seed000")],
    ]
    for argv in jobs:
        assert main(argv) == 0, argv
    files = {
        f"{job}/{name}": out / job / name
        for job in ("replay", "override")
        for name in ("state.npz", "snapshot.npz", "summary.json")
    }
    for job in ("simulate", "simulate-seed000"):
        files[f"{job}/result.npz"] = out / job / "result.npz"
        files[f"{job}/summary.json"] = out / job / "summary.json"
    files["whatif/response.json"] = _whatif_answer(out)
    return files


def _expected() -> dict[str, Any]:
    return dict(json.loads((GOLDEN / "digests.json").read_text(encoding="utf-8")))


def test_outputs_are_byte_identical_to_the_golden_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)
    expected = _expected()
    files = produce(tmp_path)
    assert sorted(files) == sorted(expected)
    changed = [name for name, path in files.items() if _digest(path) != expected[name]]
    # The small JSON files are kept whole, so a failure can show what moved.
    for name in changed:
        kept = GOLDEN / name.replace("/", "__")
        if kept.exists():
            assert _normalised(files[name].read_bytes()).decode() == kept.read_text(encoding="utf-8")
    assert not changed, f"outputs differ from tests/golden: {changed}"


def write_golden(out: Path) -> None:
    files = produce(out)
    digests = {name: _digest(path) for name, path in sorted(files.items())}
    (GOLDEN / "digests.json").write_text(json.dumps(digests, indent=1) + "\n", encoding="utf-8")
    for name in ("replay/summary.json", "override/summary.json"):
        (GOLDEN / name.replace("/", "__")).write_bytes(_normalised(files[name].read_bytes()))


if __name__ == "__main__":
    import tempfile

    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: python -m tests.test_golden --write")
    import os

    os.chdir(ROOT)
    with tempfile.TemporaryDirectory() as tmp:
        write_golden(Path(tmp))
    print(f"golden files written to {GOLDEN}")
