"""Zenoh session configurations: the embedded router and the clients that join it.

Both turn multicast scouting off: processes find each other only through explicit endpoints
(``tcp/127.0.0.1:7447`` by default), so nothing leaks onto the LAN and nothing else joins.
"""

from __future__ import annotations

import json
from pathlib import Path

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
    listen: str | None = DEFAULT_ENDPOINT,
    *,
    extra: dict | None = None,
    file: str | Path | None = None,
) -> zenoh.Config:
    """A router-mode config listening on ``listen`` with multicast scouting off.

    ``extra`` is merged at the top level (e.g. ``access_control`` and ``transport`` sections for
    user/password authentication, issue 7). ``file`` starts from a zenohd configuration file
    (JSON5, the one docker-compose mounts into ``zenohd``) instead of an empty config; as with
    ``zenohd --config FILE --listen E``, ``listen`` then replaces the file's listen endpoints
    (``None`` keeps them), and mode router and scouting off are enforced on top of the file.
    """
    cfg = _base("router")
    if listen is not None:
        cfg["listen"] = {"endpoints": [_check_endpoint(listen)]}
    if extra:
        cfg.update(extra)
    if file is None:
        if listen is None:
            raise ValueError("a router needs a listen endpoint or a config file")
        return zenoh.Config.from_json5(json.dumps(cfg))
    conf = zenoh.Config.from_file(str(file))
    # insert leaf by leaf so the file's other settings under the same sections survive
    for key, value in _leaves(cfg):
        conf.insert_json5(key, json.dumps(value))
    return conf


def _leaves(tree: dict, prefix: str = "") -> list[tuple[str, object]]:
    """``("a/b/c", value)`` for every non-dict value of a nested dict (zenoh config paths)."""
    out: list[tuple[str, object]] = []
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out += _leaves(value, path + "/")
        else:
            out.append((path, value))
    return out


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
