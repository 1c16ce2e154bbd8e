"""The residual split-brain risk, shown: a standby cut off from the leader takes over.

A router process; the leader and the standby are Zenoh clients of it, the standby through a
TCP proxy the test cuts. Cut off, the standby sees the leader's token go and no holder answer,
so it takes over while the leader lives (README, Hot standby: what remains). When the link is
back both tokens are visible, and every client refuses the line (``TwoDaemons``, a 503 from
the API) instead of mixing two states: not a silent split.
"""

import signal
import time
from pathlib import Path

import pytest
import zenoh

from services.bus.client import TwinClient, TwoDaemons
from services.bus.settings import ZenohSettings
from tests.services.daemon.test_standby import Tokens, end, started
from tests.services.faults.proxy import TcpProxy
from tests.services.faults.test_network import start_router, stop
from tests.services.zenoh_util import free_port, wait_for

CLIENT = ("--mode", "client", "--reconnect-max-s", "0.5")


# timing-sensitive under load: failed once in a clean-clone CI run on 2 busy cores and passes
# alone, so it runs with -m slow
@pytest.mark.slow
def test_a_partitioned_standby_takes_over_and_clients_refuse_two_daemons(tmp_path: Path) -> None:
    router_port, proxy_port = free_port(), free_port()
    router = start_router(router_port)
    proxy = TcpProxy(proxy_port, router_port)
    leader = standby = None
    try:
        config = ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{router_port}",),
                               multicast_scouting=False)
        with zenoh.open(config.zenoh_config()) as session:
            tokens = Tokens()
            session.liveliness().declare_subscriber("lubtwin/demo/daemon/*", tokens, history=True)
            leader = started(router_port, tmp_path / "leader", *CLIENT)
            wait_for(lambda: bool(tokens.put), timeout=30.0, what="the leader's token")
            (leader_zid,) = list(tokens.put)
            standby = started(proxy_port, tmp_path / "standby", "--standby", *CLIENT)
            client = TwinClient(session, "demo", timeout_s=2.0)
            assert client.holder(1.0) == leader_zid  # following: one holder
            proxy.cut()
            time.sleep(3.0)  # cut off, the standby finds no holder and takes over
            assert leader.poll() is None and standby.poll() is None
            proxy.restore()
            wait_for(lambda: len(client.holders(1.0)) == 2, timeout=30.0,
                     what="both tokens once the link is back")
            with pytest.raises(TwoDaemons):
                client.holder(1.0)
            # the operator's way out: stop the standby; the leader alone serves again
            end(standby, signal.SIGTERM)
            standby = None
            wait_for(lambda: client.holders(1.0) == [leader_zid], timeout=30.0,
                     what="the leader alone")
    finally:
        for proc in (leader, standby):
            if proc is not None:
                end(proc, signal.SIGTERM)
        proxy.close()
        stop(router)
