"""A generated network's rail greasers sit where the flange is in contact, whatever dx.

The generator (``services/tools/network/generate.py``) puts each unit 15 m past a curve's
entry transition, on the circular arc. The model's wheels take up rail grease only in flange
contact (seed 000 §2), so an applicator partly before the contact's onset loses that part of
every shot, and which part depends on the segment the onset falls in: at 15 m into the curve
(the old placement, in a 55-120 m transition) 0, 50 or 100 % of a 2 m applicator lay on
contact segments at dx 0.5, 1 and 2 m (docs/transport.md, "Generated lines").

Checked two ways: the chainages by hand from the line files (T2 is T1 mirrored: a curve
``[s, e]`` of T1 is ``[L - e, L - s]`` of T2), and every segment the applicator overlaps in
flange contact for every guiding wheelset, at dx 0.5, 1 and 2 m and at 0.8, 1 and 1.2 times
the profile's speed (the measured-speed bins), on the estimated contact (``twin.contact``).
"""

import functools
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from schemas.line import LineConfig
from schemas.loading import load_line
from services.tools.network.generate import NetworkSettings, generate_network
from twin.line_model import LineModel

LINES = 6
SEED = 18


@functools.cache
def network() -> tuple[tuple[LineConfig, dict], ...]:  # type: ignore[type-arg]
    """Seed 18's 6-line network: each line's config and its raw YAML."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "net"
        generate_network(root, seed=SEED, settings=NetworkSettings(lines=LINES, daemons=2))
        paths = sorted((root / "lines").glob("*.yaml"))
        return tuple(
            (load_line(p), yaml.safe_load(p.read_text(encoding="utf-8"))) for p in paths
        )


def test_units_sit_fifteen_metres_past_the_entry_transition() -> None:
    for _, raw in network():
        t1 = raw["tracks"][0]
        length = t1["length_m"]
        expected = []
        for c in t1["curves"]:
            if c["radius_m"] < 1000.0:
                arc = c["end_m"] - c["start_m"] - 2 * c["transition_m"]
                units = max(0, math.floor((arc - 15.0 - 2.0) / 500.0) + 1)
                outer = "right" if c["turns"] == "left" else "left"
                other = "left" if outer == "right" else "right"
                for k in range(units):
                    into = c["transition_m"] + 15.0 + 500.0 * k
                    expected.append((f"T1-{c['id']}-{k + 1}", c["start_m"] + into, outer))
                    expected.append((f"T2-{c['id']}-{k + 1}", length - c["end_m"] + into, other))
        got = [(u["id"], u["chainage_m"], u["rails"][0]) for u in raw["lubricators"]]
        assert sorted(got) == sorted(expected) and len(got) > 0, raw["id"]


@pytest.mark.parametrize("dx", [0.5, 1.0, 2.0])
def test_generated_units_grease_rail_in_flange_contact(dx: float) -> None:
    checked = 0
    for config, _ in network():
        line = LineModel(config.model_copy(update={"segment_length_m": dx}))
        consist = config.consists[0].id
        for scale in (0.8, 1.0, 1.2):
            for lub in line.lubricators.values():
                (rail,) = lub.rails
                contact = line.contact(lub.track, "forward", consist, scale)
                in_contact = np.all(contact.rails[rail].q_max_j > 0.0, axis=0)
                first = int(lub.chainage_m // dx)
                end = int(math.ceil((lub.chainage_m + lub.applicator_length_m) / dx))
                assert in_contact[first:end].all(), (
                    f"{config.id} {lub.id} at {lub.chainage_m} m (dx {dx} m, speed x{scale}): "
                    f"applicator segments {first}..{end} not all in flange contact"
                )
                checked += 1
    assert checked > 100
