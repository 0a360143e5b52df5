"""Zenoh session configurations: the embedded router and the clients that join it.

Both turn multicast scouting off: processes find each other only through explicit endpoints
(``tcp/127.0.0.1:7447`` by default), so nothing leaks onto the LAN and nothing else joins.
"""

from __future__ import annotations

import json

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _check_endpoint(endpoint: str) -> str:
    """Minimal sanity check of a Zenoh locator such as ``tcp/127.0.0.1:7447``."""
    if not isinstance(endpoint, str) or "/" not in endpoint or not endpoint.split("/", 1)[1]:
        raise ValueError(f"invalid zenoh endpoint {endpoint!r}; expected e.g. tcp/127.0.0.1:7447")
    return endpoint


def _base(mode: str) -> dict:
    return {
        "mode": mode,
        "scouting": {
            "multicast": {"enabled": False},
            # gossip only spreads locators between peers/routers; clients talk through the
            # router, so it is not needed and kept off for a closed, explicit topology
            "gossip": {"enabled": False},
        },
    }


def _auth(cfg: dict, user: str | None, password: str | None) -> None:
    """Add ``transport/auth/usrpwd`` credentials (client side) when both are given."""
    if (user is None) != (password is None):
        raise ValueError("give both user and password, or neither")
    if user is not None:
        cfg.setdefault("transport", {})["auth"] = {"usrpwd": {"user": user, "password": password}}


def router_config(
    listen: str = DEFAULT_ENDPOINT,
    *,
    extra: dict | None = None,
) -> zenoh.Config:
    """A router-mode config listening on ``listen`` with multicast scouting off.

    ``extra`` is merged at the top level (e.g. ``access_control`` and ``transport`` sections for
    user/password authentication, issue 7).
    """
    cfg = _base("router")
    cfg["listen"] = {"endpoints": [_check_endpoint(listen)]}
    if extra:
        cfg.update(extra)
    return zenoh.Config.from_json5(json.dumps(cfg))


def client_config(
    connect: str = DEFAULT_ENDPOINT,
    *,
    user: str | None = None,
    password: str | None = None,
) -> zenoh.Config:
    """A client-mode config that connects to the router at ``connect``; scouting off.

    ``user``/``password`` set user/password authentication for routers that require it.
    """
    cfg = _base("client")
    cfg["connect"] = {"endpoints": [_check_endpoint(connect)]}
    _auth(cfg, user, password)
    return zenoh.Config.from_json5(json.dumps(cfg))
