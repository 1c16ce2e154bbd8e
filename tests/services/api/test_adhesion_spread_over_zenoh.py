"""The spread of adhesion mu through the API over Zenoh: a real daemon, a real uvicorn server.

``lubtwin api`` asks the daemon for a rail's fields (``state/*/<track>/<rail>``), the members'
``adhesion_spread`` among them. Expected: a reference handler fed the same events in process,
its members' percentiles of adhesion mu as the bus carries them (float32), rounded as the JSON
answer rounds; and the exact float32 bytes of the binary answer.
"""

from pathlib import Path

import httpx2
import numpy as np
import zenoh

from schemas.loading import load_line
from services.api import ApiServer, create_app
from services.api.sources.zenoh import ZenohSource
from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.daemon.daemon import Daemon
from tests.services.daemon.test_ensemble_daemon import BLOCK, MEMBERS, events, settings
from tests.services.zenoh_util import Collector, client_config, free_port, wait_for
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TwinModel


def test_the_api_over_zenoh_gives_the_daemons_spread_of_adhesion(tmp_path: Path) -> None:
    port = free_port()
    daemon = Daemon(settings(tmp_path, port), [load_line("demo")])
    daemon.start()
    api = ApiServer(create_app(ZenohSource(
        ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False),
        [with_members(load_line("demo"), MEMBERS)],
    )), "127.0.0.1", free_port())
    try:
        api.start(timeout_s=60.0)
        line = LineModel(with_members(load_line("demo"), MEMBERS))
        reference = TwinHandler(TwinModel(line))
        inputs = events(12)
        with zenoh.open(client_config(port)) as session:
            acks = Collector()
            session.declare_subscriber("lubtwin/demo/acks", acks)
            for kind, payload in inputs:
                assert reference.handle_raw(kind, payload).accepted
                session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)
            wait_for(lambda: acks.count() == len(inputs), what="every event acked")
        want = reference.current_fields("T1")[1].adhesion_spread
        assert want is not None and reference.model.total_tor_mg() > 0.0
        with httpx2.Client(base_url=api.url, timeout=30.0) as http:
            wait_for(lambda: http.get("/ready").json()["ready"], timeout=60.0, what="API ready")
            body = http.get("/v1/lines/demo/state/fields/T1/right").json()
            for k, name in enumerate(("adhesion_mu_p10", "adhesion_mu_p50", "adhesion_mu_p90")):
                assert body[name] == np.round(want[k].astype(np.float64), 6).tolist(), name
            binary = http.get("/v1/lines/demo/state/fields/T1/right",
                              params={"quantity": "adhesion_mu_p90", "format": "binary"})
            assert binary.status_code == 200
            assert binary.content == want[2].astype("<f4").tobytes()
    finally:
        api.stop()
        daemon.stop()
