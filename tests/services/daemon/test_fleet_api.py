"""One API process for a whole network: it does not build every line's contact before use.

The JIT is compiled once per process, so ``ZenohSource.open`` warms one line; the others'
contact caches (about 0.8 MB per km of track, README "Sizing a deployment") are built when a
request first needs them. The API answering every line of a fleet is
``tests/services/daemon/test_fleet.py``.
"""

from schemas.line import LineConfig
from services.api.sources.zenoh import ZenohSource
from services.bus.ports import free_loopback_port
from tests.services.daemon.fleet_rig import line_config
from tests.services.zenoh_util import listen_settings


def test_an_api_of_many_lines_warms_one_and_builds_the_others_on_use() -> None:
    configs = [LineConfig.model_validate(line_config(i, length_m=1500.0)) for i in (1, 2, 3)]
    source = ZenohSource(listen_settings(free_loopback_port()), configs)
    source.open()
    try:
        cached = {name: len(source.line_model(name).contact_cache) for name in ("L01", "L02", "L03")}
        assert cached["L01"] > 0 and cached["L02"] == cached["L03"] == 0
        line = source.line_model("L03")
        assert line.contact("T1", "forward", "train") is line.contact("T1", "forward", "train")
    finally:
        source.close()
