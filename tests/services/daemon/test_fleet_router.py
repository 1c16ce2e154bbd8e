"""``lubtwin router``: the router process of a fleet keeps the deployment's rules (README, Security).

Loopback unless told, plain TCP beyond loopback refused, its admin space closed (as
``docker/zenoh/router.json5``), a secure config file's mutual TLS and access control kept.
"""

import json
from pathlib import Path

import pytest
import zenoh

from services.bus.ports import free_loopback_port
from services.bus.settings import ZenohSettings
from services.cli.main import build_parser, main
from services.cli.router import router_config, router_settings

DOCKER = Path(__file__).resolve().parents[3] / "docker" / "zenoh"


def settings_of(*argv: str) -> ZenohSettings:
    """The router's settings for ``lubtwin router ARGV``."""
    return router_settings(build_parser().parse_args(["router", *argv]))


def test_the_router_listens_on_loopback_and_closes_its_admin_space() -> None:
    settings = settings_of()
    assert settings.mode == "router" and settings.multicast_scouting is False
    (endpoint,) = settings.listen
    assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0")
    config = router_config(settings)
    assert json.loads(config.get_json("adminspace/permissions")) == {"read": False, "write": False}
    port = free_loopback_port()
    with zenoh.open(router_config(settings_of("--listen", f"tcp/127.0.0.1:{port}"))) as router:
        client = ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        with zenoh.open(client.zenoh_config()) as session:
            # whoever reaches the router learns nothing of the sessions and routes behind it
            # (a session always sees its own admin space: only the router's counts)
            replies = list(session.get("@/**", timeout=2.0))
            keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
            assert keys and all(k.startswith(f"@/{session.zid()}/") for k in keys)
            assert not [k for k in keys if k.startswith(f"@/{router.zid()}/")]


def test_a_secure_config_file_keeps_mutual_tls_and_access_control() -> None:
    settings = settings_of("--zenoh-config", str(DOCKER / "router-secure.json5"))
    config = router_config(settings)
    assert json.loads(config.get_json("access_control/enabled")) is True
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(config.get_json("mode")) == "router"
    assert settings.listen_endpoints() == ("tls/[::]:7447",)  # beyond loopback: TLS only
    assert json.loads(config.get_json("adminspace/permissions")) == {"read": False, "write": False}


@pytest.mark.parametrize(("argv", "said"), [
    (["--mode", "peer"], "a router runs in router mode"),
    (["--listen", "tcp/0.0.0.0:7447"], "beyond loopback"),
    (["--zenoh-config", "/nonexistent/router.json5"], "Zenoh config /nonexistent/router.json5"),
])
def test_the_router_refuses_what_it_must_not_do(
    argv: list[str], said: str, capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["router", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lubtwin router: error:") and said in err and "Traceback" not in err
