"""One API for a network: a line whose daemon is missing does not close the others.

Readiness was one flag for every line (``ZenohSource.readiness``): while one daemon of a
network was lost or too busy to answer its state query, the API answered 503 for every line.
Now each line's request asks only its own daemon; ``/ready`` still needs them all.
"""

from pathlib import Path

import httpx2

from schemas.line import LineConfig
from services.api import ApiServer, ApiSettings, create_app
from services.api.sources.zenoh import ZenohSource
from services.bus.settings import ZenohSettings
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.daemon.fleet_rig import line_config
from tests.services.zenoh_util import free_port, listen_settings, wait_for


def test_a_line_without_its_daemon_answers_503_and_the_others_200(tmp_path: Path) -> None:
    served, missing = (LineConfig.model_validate(line_config(i, length_m=1500.0)) for i in (1, 2))
    port = free_port()
    daemon = Daemon(DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port),
                                   mcap_log=False), [served])
    daemon.start()
    api = ApiServer(create_app(ZenohSource(
        ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False),
        [served, missing],
    ), ApiSettings()), "127.0.0.1", free_port())
    try:
        api.start(timeout_s=60.0)
        with httpx2.Client(base_url=api.url, timeout=30.0) as client:
            wait_for(lambda: client.get(f"/v1/lines/{served.id}").status_code == 200,
                     timeout=60.0, what="the served line to answer")
            gone = client.get(f"/v1/lines/{missing.id}")
            assert gone.status_code == 503, gone.text
            assert missing.id in gone.json()["error"]["message"], gone.text
            assert client.get(f"/v1/lines/{served.id}/residuals").status_code == 200
            ready = client.get("/ready")
            assert ready.status_code == 503 and missing.id in ready.json()["reason"], ready.text
    finally:
        api.stop()
        daemon.stop()
