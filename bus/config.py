"""Zenoh session configurations: the embedded router and the clients that join it, and
zenoh's own logging.

Both turn multicast scouting off: processes find each other only through explicit endpoints
(``tcp/127.0.0.1:7447`` by default), so nothing leaks onto the LAN and nothing else joins.
Both cap the size of a message they accept (:data:`ZENOH_MAX_MESSAGE_SIZE`, zenoh's
``transport/link/rx/max_message_size``, default 1 GiB): a larger message is dropped by the
receiving transport (router or client) after at most that many bytes were buffered.

TLS (``tls/`` endpoints, :mod:`bus.tls`): a client of a ``tls/`` endpoint must be given the
run's CA certificate (``root_ca``) and verifies the router's certificate and name against it;
a client without one is refused here, never connected without verification. A router
listening on ``tls/`` needs its key and certificate (:func:`router_tls`).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import zenoh

from bus.tls import check_pem_certificate, is_tls

log = logging.getLogger("bus")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

MAX_MESSAGE_BYTES = 4 * 1024 * 1024
"""Largest payload a process puts (4 MiB, :meth:`bus.Bus.put` refuses more): 8x the largest
legitimate message, a LinkMsg with r (N, M) float32 at the paper's largest size N = 12,
M = B*T = 10,000 (480,093 B encoded); fits N * M up to ~1.04 million (N = 12, M ~ 87,000)."""
WIRE_OVERHEAD_BYTES = 64 * 1024
"""What zenoh may add to a payload in one network message (key expression, headers,
extensions; measured: under 100 B for our keys), so a payload of MAX_MESSAGE_BYTES passes."""
ZENOH_MAX_MESSAGE_SIZE = MAX_MESSAGE_BYTES + WIRE_OVERHEAD_BYTES
"""``transport/link/rx/max_message_size`` of every router and client of a run."""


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


def transport_limits(max_message_size: int = ZENOH_MAX_MESSAGE_SIZE) -> dict:
    """The ``transport`` settings that bound what a peer can make this process buffer (for a
    zenohd config: merge into its ``transport`` section):

    - ``link/rx/max_message_size``: the largest message its links accept (zenoh's default is
      1 GiB); a larger one is dropped by the receiving transport, the link stays up;
    - ``shared_memory/enabled`` false: zenoh's default (on, with "transport optimization")
      passes a message of 3 KB or more between processes of one host by reference to a
      shared-memory segment of the *sender's* choosing, past ``max_message_size`` (measured,
      eclipse-zenoh 1.10.2: 4 MB messages over a 4 MB cap were delivered that way).
    """
    if isinstance(max_message_size, bool) or not isinstance(max_message_size, int):
        raise ValueError(f"max_message_size must be an int, got {max_message_size!r}")
    if max_message_size < 65_536:
        raise ValueError(f"max_message_size {max_message_size} < 65536 (one batch)")
    return {
        "link": {"rx": {"max_message_size": max_message_size}},
        "shared_memory": {"enabled": False},
    }


def _merge(into: dict, extra: dict) -> dict:
    """Merge ``extra`` into ``into`` recursively (dicts merge, other values replace)."""
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value
    return into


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
    max_message_size: int = ZENOH_MAX_MESSAGE_SIZE,
) -> zenoh.Config:
    """A router-mode config listening on ``listen`` with multicast scouting off.

    ``extra`` is merged section by section (e.g. ``access_control`` and ``transport`` sections
    for user/password authentication, issue 7). ``file`` starts from a zenohd configuration
    file (JSON5, the one docker-compose mounts into ``zenohd``) instead of an empty config; as
    with ``zenohd --config FILE --listen E``, ``listen`` then replaces the file's listen
    endpoints (``None`` keeps them), and mode router and scouting off are enforced on top of
    the file. The message-size cap (:func:`transport_limits`) is enforced on top of both.
    """
    cfg = _base("router")
    if listen is not None:
        cfg["listen"] = {"endpoints": [_check_endpoint(listen)]}
    if extra:
        _merge(cfg, extra)
    _merge(cfg, {"transport": transport_limits(max_message_size)})
    if file is None:
        if listen is None:
            raise ValueError("a router needs a listen endpoint or a config file")
        conf = zenoh.Config.from_json5(json.dumps(cfg))
    else:
        conf = zenoh.Config.from_file(str(file))
        # insert leaf by leaf so the file's other settings under the same sections survive
        for key, value in _leaves(cfg):
            conf.insert_json5(key, json.dumps(value))
    _check_router_tls(conf, file)
    return conf


def router_tls(private_key: str | Path, certificate: str | Path) -> dict:
    """The router's ``transport`` section for ``tls/`` listen endpoints: its private key and
    certificate (PEM files, e.g. :func:`bus.tls.write_router_files`'s)."""
    return {
        "link": {
            "tls": {"listen_private_key": str(private_key), "listen_certificate": str(certificate)}
        }
    }


def _check_router_tls(conf: zenoh.Config, file: str | Path | None) -> None:
    """A router listening on ``tls/`` has a key and a certificate (zenoh would only say it
    cannot open the endpoint)."""
    endpoints = json.loads(conf.get_json("listen/endpoints")) or []
    if isinstance(endpoints, dict):  # per-mode endpoints: {"router": [...], ...}
        endpoints = endpoints.get("router") or []
    tls_endpoints = [e for e in endpoints if is_tls(e)]
    if not tls_endpoints:
        return
    tls = json.loads(conf.get_json("transport/link/tls"))
    where = f" in {file}" if file is not None else ""
    missing = [k for k in ("listen_private_key", "listen_certificate") if not tls.get(k)]
    if missing:
        raise ValueError(
            f"the router listens on {', '.join(tls_endpoints)} but has no "
            f"transport/link/tls/{' or '.join(missing)}{where} (matrpo-access --tls writes them)"
        )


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
    root_ca: str | Path | None = None,
    max_message_size: int = ZENOH_MAX_MESSAGE_SIZE,
) -> zenoh.Config:
    """A client-mode config that connects to the router at ``connect``; scouting off; the
    message-size cap (:func:`transport_limits`, also behind a router that has none).

    ``user``/``password`` set user/password authentication for routers that require it.
    ``root_ca`` (a PEM file: the run's CA certificate) is required for a ``tls/`` endpoint and
    refused for any other: the client trusts only that CA and checks that the router's
    certificate names the endpoint's host (``verify_name_on_connect``).
    """
    _check_endpoint(connect)
    cfg = _base("client")
    cfg["connect"] = {"endpoints": [connect]}
    cfg["transport"] = transport_limits(max_message_size)
    if is_tls(connect):
        if root_ca is None:
            raise ValueError(
                f"endpoint {connect} is TLS but no CA certificate was given to verify the "
                "router (root_ca_certificate in the credentials file: matrpo-access --tls)"
            )
        ca = check_pem_certificate(root_ca).resolve()
        cfg["transport"]["link"]["tls"] = {
            "root_ca_certificate": str(ca),
            "verify_name_on_connect": True,
        }
    elif root_ca is not None:
        raise ValueError(
            f"a CA certificate ({root_ca}) was given but endpoint {connect} is not TLS: "
            "connect to the router's tls/ endpoint"
        )
    _auth(cfg, user, password)
    return zenoh.Config.from_json5(json.dumps(cfg))


# ---------------------------------------------------------------------- zenoh's own logging

CONFIG_LOG_TARGETS = ("zenoh::api::session", "zenoh_config")
"""Log targets of zenoh that print a session's config, credentials included (measured,
eclipse-zenoh 1.10.2: ``zenoh::api::session`` DEBUG ``Config: ...`` shows
``transport/auth/usrpwd/password`` in clear); :func:`safe_rust_log` holds them at info."""
_LEVELS = ("off", "error", "warn", "info", "debug", "trace")
_SAFE_LEVEL = "info"


def safe_rust_log(spec: str | None) -> str | None:
    """``RUST_LOG`` directives ``spec`` with the :data:`CONFIG_LOG_TARGETS` held at info or
    quieter (None for None or empty: zenoh logging stays off).

    Every directive that would set one of those targets (or a target inside them) is replaced
    by ``target=<min(its effective level, info)>``; span directives (``[...]``), which could
    enable events whatever their target, are dropped (logged). Other directives are kept, so
    ``RUST_LOG=debug`` still gives zenoh's debug output, without the config.
    """
    if spec is None or not spec.strip():
        return None
    default: str | None = None
    targets: list[tuple[str, str]] = []  # (target, level) in the user's order
    kept: list[str] = []
    for raw in spec.split(","):
        directive = raw.strip()
        if not directive:
            continue
        if "[" in directive or "{" in directive:
            log.warning("RUST_LOG: span directive %r ignored (could log credentials)", directive)
            continue
        target, sep, level = directive.partition("=")
        target, level = target.strip(), level.strip().lower()
        if not sep and target.lower() in _LEVELS:  # a bare level: the default
            default = target.lower()
            kept.append(directive)
            continue
        level = level if sep else "trace"  # a bare target enables everything of it
        if level not in _LEVELS:
            log.warning("RUST_LOG: directive %r has an unknown level; ignored", directive)
            continue
        targets.append((target, level))
        if not any(target.startswith(t) for t in CONFIG_LOG_TARGETS):
            kept.append(directive)
    for secret in CONFIG_LOG_TARGETS:
        # tracing's EnvFilter: the longest target that is a prefix of the event's wins
        matching = [(t, lv) for t, lv in targets if secret.startswith(t) or t.startswith(secret)]
        effective = max(matching, key=lambda tl: len(tl[0]))[1] if matching else default
        effective = effective or _SAFE_LEVEL
        clamp = min(effective, _SAFE_LEVEL, key=_LEVELS.index)
        kept.append(f"{secret}={clamp}")
    return ",".join(kept)


_log_initialised = False


def init_zenoh_log() -> None:
    """Send zenoh's own log to stdout as ``RUST_LOG`` asks (nothing without it), through
    :func:`safe_rust_log`, so no ``RUST_LOG`` can make zenoh print credentials. Once per
    process; later calls (and zenoh's own re-initialisation) are no-ops."""
    global _log_initialised
    if _log_initialised:
        return
    _log_initialised = True
    original = os.environ.get("RUST_LOG")
    spec = safe_rust_log(original)
    if spec is None:
        return
    os.environ["RUST_LOG"] = spec  # zenoh reads the variable in the call below
    try:
        zenoh.try_init_log_from_env()
    finally:
        os.environ["RUST_LOG"] = original
