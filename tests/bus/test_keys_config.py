"""Key expressions and Zenoh configs (no network)."""

import json

import pytest

from bus import (
    action_key,
    alive_key,
    all_action_keys,
    all_alive_keys,
    all_keys,
    client_config,
    ctl_key,
    kx_key,
    link_key,
    obs_key,
    prefix,
    router_config,
    scale_key,
)


def test_keys_under_run_prefix():
    assert prefix("r1") == "matrpo/r1"
    assert all_keys("r1") == "matrpo/r1/**"
    assert obs_key("r1", 2) == "matrpo/r1/env/obs/2"
    assert action_key("r1", 0) == "matrpo/r1/agent/0/action"
    assert all_action_keys("r1") == "matrpo/r1/agent/*/action"
    assert link_key("r1", 0, 2, 2) == "matrpo/r1/link/0-2/2"
    assert scale_key("r1", 1) == "matrpo/r1/scale/1"
    assert kx_key("r1", 2) == "matrpo/r1/kx/2"
    assert ctl_key("r1", "start") == "matrpo/r1/ctl/start"
    assert alive_key("r1", "agent", 3) == "matrpo/r1/alive/agent/3"
    assert alive_key("r-2.x_y", "env", "server") == "matrpo/r-2.x_y/alive/env/server"
    assert all_alive_keys("r1") == "matrpo/r1/alive/**"
    assert all_alive_keys("r1", "agent") == "matrpo/r1/alive/agent/*"


@pytest.mark.parametrize(
    "run", ["", "a/b", "a*", "**", "$x", "a#b", "a?b", "a b", "..", "x\n", 3, None]
)
def test_bad_run_ids(run):
    with pytest.raises(ValueError, match="run id"):
        prefix(run)


@pytest.mark.parametrize(
    "call",
    [
        lambda: obs_key("r", -1),
        lambda: obs_key("r", "1"),
        lambda: obs_key("r", True),
        lambda: kx_key("r", -1),
        lambda: scale_key("r", "total"),
        lambda: link_key("r", 1, 0, 1),
        lambda: link_key("r", 0, 1, 2),
        lambda: ctl_key("r", "a/b"),
        lambda: alive_key("r", "agent", "*"),
        lambda: alive_key("r", "ag/ent", 1),
    ],
)
def test_bad_key_parts(call):
    with pytest.raises(ValueError):
        call()


def _get(cfg, key):
    return json.loads(cfg.get_json(key))


def test_router_config():
    cfg = router_config("tcp/127.0.0.1:12345")
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:12345"]
    assert _get(cfg, "scouting/multicast/enabled") is False


def test_client_config_and_auth():
    cfg = client_config("tcp/127.0.0.1:12345")
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:12345"]
    assert _get(cfg, "scouting/multicast/enabled") is False
    cfg = client_config("tcp/127.0.0.1:1", user="agent0", password="pw")
    assert _get(cfg, "transport/auth/usrpwd/user") == "agent0"
    with pytest.raises(ValueError, match="both"):
        client_config("tcp/127.0.0.1:1", user="agent0")


@pytest.mark.parametrize("endpoint", ["", "127.0.0.1:7447", "tcp/"])
def test_bad_endpoint(endpoint):
    with pytest.raises(ValueError, match="endpoint"):
        client_config(endpoint)
