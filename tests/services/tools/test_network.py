"""A generated network: deterministic bytes, configs that load, seed 000's rule, the sizes asked."""

import math
from functools import cache
from pathlib import Path

import pytest
import yaml

from schemas.line import LineConfig
from schemas.loading import load_line
from services.cli.main import main
from services.tools.network.generate import NetworkSettings, generate_network
from services.tools.network.manifest import NetworkError, NetworkManifest, read_manifest


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@cache
def full_network(root: Path) -> NetworkManifest:
    return generate_network(root / "net", seed=18)


@pytest.fixture(scope="module")
def network(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, NetworkManifest]:
    root = tmp_path_factory.mktemp("network")
    return root / "net", full_network(root)


def naive_lubricator_count(raw: dict) -> int:  # type: ignore[type-arg]
    """Seed 000's rule by hand on the arcs: a unit 15 m past the entry transition of every
    curve under 1000 m, then every 500 m while its 2 m applicator stays on the arc.

    The reverse track (T2) has the same curves mirrored: the same lengths, the same count.
    """
    count = 0
    for curve in raw["tracks"][0]["curves"]:
        if curve["radius_m"] < 1000.0:
            arc = curve["end_m"] - curve["start_m"] - 2 * curve["transition_m"]
            count += max(0, math.floor((arc - 15.0 - 2.0) / 500.0) + 1)
    return 2 * count


def test_two_runs_give_the_same_bytes(tmp_path: Path) -> None:
    settings = NetworkSettings(lines=6, daemons=2)
    generate_network(tmp_path / "a", seed=3, settings=settings)
    generate_network(tmp_path / "b", seed=3, settings=settings)
    generate_network(tmp_path / "c", seed=4, settings=settings)
    first = tree(tmp_path / "a")
    assert first == tree(tmp_path / "b")
    assert len(first) == 6 + 2 + 1  # lines, the two consists, the manifest
    assert first != tree(tmp_path / "c")


def test_every_line_loads_validates_and_follows_seed_000s_rule(
    network: tuple[Path, NetworkManifest],
) -> None:
    root, manifest = network
    assert read_manifest(root) == manifest
    for entry in manifest.lines:
        path = root / entry.file
        config = load_line(path)
        LineConfig.model_validate(config.model_dump())  # round trip validates too
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
        assert [t.id for t in config.tracks] == ["T1", "T2"] and config.tracks[1].reverse_of == "T1"
        assert entry.lubricators == naive_lubricator_count(raw) > 0
        assert entry.length_km == raw["tracks"][0]["length_m"] / 1000
        assert config.traffic.turnaround_min == 6.0


def test_the_network_has_the_size_asked(network: tuple[Path, NetworkManifest]) -> None:
    root, manifest = network
    lengths = [line.length_km for line in manifest.lines]
    assert len(lengths) == 40 and min(lengths) >= 20.0 and max(lengths) <= 80.0
    assert abs(sum(lengths) - 2000.0) < 30.0  # stratified draws: about 2,000 km of route
    assert manifest.track_km == pytest.approx(2 * manifest.route_km)
    radii, sharp, curved_m = [], 0, 0.0
    departures = 0
    for entry in manifest.lines:
        raw = yaml.safe_load((root / entry.file).read_text(encoding="utf-8"))
        for curve in raw["tracks"][0]["curves"]:
            radii.append(curve["radius_m"])
            sharp += curve["radius_m"] < 1000
            curved_m += curve["end_m"] - curve["start_m"]
            assert 0 <= curve["cant_mm"] <= 150
        # the timetable by hand: ceil(period / headway) departures per period and track
        for period in raw["traffic"]["periods"]:
            h0, m0 = map(int, period["start"].split(":"))
            h1, m1 = map(int, period["end"].split(":"))
            minutes = (h1 * 60 + m1) - (h0 * 60 + m0)
            departures += 2 * math.ceil(minutes / period["headway_min"])
    assert min(radii) >= 250 and max(radii) <= 4000
    assert 0.4 < sharp / len(radii) < 0.6  # log-uniform 250-4000 m: half below 1000 m
    assert 0.2 < curved_m / (1000 * sum(lengths)) < 0.5
    assert 18_000 < departures < 22_000  # about 20,000 passages a day


def test_the_daemons_share_the_lines_evenly(network: tuple[Path, NetworkManifest]) -> None:
    _, manifest = network
    served = sorted(name for daemon in manifest.daemons for name in daemon.lines)
    assert served == sorted(line.id for line in manifest.lines)
    loads = [daemon.track_km for daemon in manifest.daemons]
    assert len(loads) == 4 and max(loads) - min(loads) < 2 * 80.0
    for daemon in manifest.daemons:
        km = sum(line.track_km for line in manifest.lines if line.id in daemon.lines)
        assert daemon.track_km == pytest.approx(km, abs=0.1)


def test_bad_requests_are_refused_with_what_was_expected(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(NetworkError, match=r"--lines must be within 1\.\.400"):
        generate_network(tmp_path / "x", settings=NetworkSettings(lines=0))
    with pytest.raises(NetworkError, match="--daemons must be within 1..2"):
        generate_network(tmp_path / "x", settings=NetworkSettings(lines=2, daemons=3))
    generate_network(tmp_path / "y", settings=NetworkSettings(lines=1, daemons=1))
    assert main(["network", "generate", "--lines", "1", "--daemons", "1", "--out",
                 str(tmp_path / "y")]) == 2
    assert "already holds a network" in capsys.readouterr().err
    manifest = tmp_path / "y" / "network.yaml"
    escaping = manifest.read_text(encoding="utf-8").replace("file: lines/n01.yaml",
                                                             "file: ../../etc/n01.yaml")
    manifest.write_text(escaping, encoding="utf-8")
    with pytest.raises(NetworkError, match="must be a path inside the network directory"):
        read_manifest(tmp_path / "y")
    manifest.write_text("network: y\nlines: []\n", encoding="utf-8")
    with pytest.raises(NetworkError, match="network.yaml"):
        read_manifest(tmp_path / "y")
    (tmp_path / "y" / "network.yaml").write_bytes(b"#" * (4 * 2**20 + 1))
    with pytest.raises(NetworkError, match="a manifest is at most 4194304 bytes"):
        read_manifest(tmp_path / "y")
    with pytest.raises(NetworkError, match="cannot read the network manifest"):
        read_manifest(tmp_path / "nowhere")
