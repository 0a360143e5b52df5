"""Authentication and access control for a run's Zenoh router (issue 7).

The router authenticates every client by user name and password (``transport/auth/usrpwd``, a
dictionary file of ``user:password`` lines) and filters every message by an ``access_control``
policy generated from the run's key space, its communication graph and its mode: default
**deny**, and for each process exactly the keys it uses (``bus.keys``):

================  =============================================================================
process (user)    may put / declare a token          may subscribe / watch
================  =============================================================================
``env_server``    ``env/obs/<q>`` for every q,       ``agent/*/action``, ``ctl/error/*``;
                  ``ctl/done``, ``ctl/error/env``;    tokens ``alive/agent/*`` (centralized:
                  token ``alive/env/0``               ``alive/central/*``)
``agent_<q>``     ``agent/<q>/action``,              ``env/obs/<q>``, ``link/<i>-<j>/<other>``
                  ``link/<i>-<j>/<q>`` on its links,  on its links, ``kx/<p>`` and
                  ``kx/<q>``, ``scale/<q>``,          ``scale/<p>`` of every other agent p,
                  ``ctl/error/agent_<q>``;            ``ctl/error/*``; tokens of ``env/0``,
                  token ``alive/agent/<q>``           its neighbours and every other agent
``central``       ``agent/<q>/action`` for every q,  ``env/obs/<q>`` for every q,
                  ``ctl/error/central``; token        ``ctl/error/*``; token ``alive/env/0``
                  ``alive/central/0``
================  =============================================================================

Each process reports a fatal error only on its own ``ctl/error/<source>`` key, so the router,
not the message, vouches for who reported it.

(Link keys only in ``matrpo`` mode, ``kx/*`` and ``scale/*`` there with N > 1; the independent
baseline has no links and sums nothing.)

How the grants become zenoh 1.x rules (``messages`` x ``flows`` seen from the router): a put
is allowed *into* the router (``ingress``) only from its publisher and *out* of it
(``egress``) only to the processes that subscribe to it; ``declare_subscriber`` ingress only
for the subscriber's own expressions; liveliness tokens likewise (``liveliness_token`` ingress
from the holder, egress to the watchers; ``declare_liveliness_subscriber`` ingress from the
watchers). A publisher must also *learn* of the subscriptions that match its keys
(``declare_subscriber`` egress, with the subscription's own expression, e.g. the env server's
wildcard ``agent/*/action``): measured with zenoh 1.10.2, a client publisher declared before
the subscriber without that grant delivers nothing (0 of 5 puts). A rule's key expression must
*include* the message's key expression (zenoh does not match on mere intersection), so the
rules list the exact expressions the code uses.

Everything here is pure (no zenoh import) except file writing; :func:`access_sections` is the
one function from (run id, graph, mode) to the router's config sections.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from bus.keys import (
    action_key,
    alive_key,
    all_action_keys,
    all_alive_keys,
    all_error_keys,
    ctl_key,
    error_key,
    kx_key,
    link_key,
    obs_key,
    scale_key,
    validate_run,
)
from run_contract.roles import AGENT, CENTRAL, Mode, agent_name
from run_contract.rundir import PRIVATE_FILE, atomic_write
from topology import Graph, incident_edges, other_end

CREDENTIALS_ENV = "MATRPO_CREDENTIALS"
"""Environment variable with the path of a process's credentials file (never the password)."""
PASSWORDS_FILE = "passwords.txt"
"""The router's dictionary file in a credentials directory: one ``user:password`` a line."""
ROOT_CA_KEY = "root_ca_certificate"
"""Key of a credentials file naming the run's CA certificate (for ``tls/`` endpoints)."""
ROUTER_ACCESS_FILE = "router_access.json5"
"""The embedded router's ``transport/auth`` + ``access_control`` sections (no secrets)."""
ENV_USER = "env_server"
CENTRAL_USER = CENTRAL
agent_user = agent_name
"""The user name (= process name) of agent q."""


@dataclass(frozen=True)
class Grants:
    """What one process does on the bus (exact key expressions from :mod:`bus.keys`)."""

    user: str
    publish: frozenset[str]
    """keys it puts on."""
    subscribe: frozenset[str]
    """key expressions it declares subscribers on."""
    tokens: frozenset[str]
    """liveliness tokens it declares."""
    watch: frozenset[str]
    """liveliness key expressions it subscribes to."""


def users(n_agents: int, mode: Mode | str) -> list[str]:
    """The processes of a run: the env server, then the N agents or the central learner."""
    return [ENV_USER, *Mode(mode).learner_names(n_agents)]


def grants(run: str, graph: Graph, mode: Mode | str) -> dict[str, Grants]:
    """Per user, the keys the process of that user uses in a run of ``mode`` on ``graph``.

    Mirrors ``env_server.server.EnvServer.start``/``loop`` and
    ``agent_node.process.AgentProcess.setup``/``scale``/``admm``/``report_error``.
    """
    validate_run(run)
    mode = Mode(mode)  # a ValueError names an unknown mode
    n = graph.n_nodes
    errors, done = all_error_keys(run), ctl_key(run, "done")
    peer_role = mode.token_role
    out = {
        ENV_USER: Grants(
            ENV_USER,
            publish=frozenset({*(obs_key(run, q) for q in range(n)), done, error_key(run, "env")}),
            subscribe=frozenset({all_action_keys(run), errors}),
            tokens=frozenset({alive_key(run, "env", 0)}),
            watch=frozenset({all_alive_keys(run, peer_role)}),
        )
    }
    if mode.is_central:
        out[CENTRAL_USER] = Grants(
            CENTRAL_USER,
            publish=frozenset({*(action_key(run, q) for q in range(n)), error_key(run, CENTRAL)}),
            subscribe=frozenset({*(obs_key(run, q) for q in range(n)), errors}),
            tokens=frozenset({alive_key(run, CENTRAL, 0)}),
            watch=frozenset({alive_key(run, "env", 0)}),
        )
        return out
    for q in range(n):
        pub = {action_key(run, q), error_key(run, agent_user(q))}
        sub = {obs_key(run, q), errors}
        watch = {alive_key(run, "env", 0)}
        if mode.runs_admm:
            for i, j in incident_edges(graph, q):
                other = other_end((i, j), q)
                pub.add(link_key(run, i, j, q))
                sub.add(link_key(run, i, j, other))
                watch.add(alive_key(run, AGENT, other))
            if n > 1:  # the secure sum of the pooled advantage scale: all-to-all
                pub |= {kx_key(run, q), scale_key(run, q)}
                for p in range(n):
                    if p != q:
                        sub |= {kx_key(run, p), scale_key(run, p)}
                        watch.add(alive_key(run, AGENT, p))
        out[agent_user(q)] = Grants(
            agent_user(q),
            publish=frozenset(pub),
            subscribe=frozenset(sub),
            tokens=frozenset({alive_key(run, "agent", q)}),
            watch=frozenset(watch),
        )
    return out


def includes(pattern: str, key: str) -> bool:
    """True if key expression ``pattern`` includes ``key`` (``*`` = one chunk, ``**`` = any
    number of chunks; the forms :mod:`bus.keys` produces)."""
    return _includes(pattern.split("/"), key.split("/"))


def _includes(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_includes(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head != "*" and head != key[0]:
        return False
    return _includes(rest, key[1:])


def _rule(rid: str, messages: list[str], flow: str, keys: Iterable[str]) -> dict | None:
    keys = sorted(set(keys))
    if not keys:
        return None
    return {
        "id": rid,
        "permission": "allow",
        "messages": messages,
        "flows": [flow],
        "key_exprs": keys,
    }


def access_control(run: str, graph: Graph, mode: str) -> dict:
    """The router's ``access_control`` section: default deny; per user exactly its grants."""
    table = grants(run, graph, mode)
    all_pub = {k for g in table.values() for k in g.publish}
    all_tok = {k for g in table.values() for k in g.tokens}
    rules, subjects, policies = [], [], []
    for user, g in table.items():
        receive = {k for k in all_pub if any(includes(s, k) for s in g.subscribe)}
        # the subscriptions of the others that match what this process publishes
        learn = {
            s
            for other in table.values()
            if other is not g
            for s in other.subscribe
            if any(includes(s, k) for k in g.publish)
        }
        seen = {t for t in all_tok if any(includes(w, t) for w in g.watch)}
        mine = [
            _rule(f"{user}/put", ["put"], "ingress", g.publish),
            _rule(f"{user}/learn-subscribers", ["declare_subscriber"], "egress", learn),
            _rule(f"{user}/subscribe", ["declare_subscriber"], "ingress", g.subscribe),
            _rule(f"{user}/receive", ["put"], "egress", receive),
            _rule(f"{user}/token", ["liveliness_token"], "ingress", g.tokens),
            _rule(f"{user}/watch", ["declare_liveliness_subscriber"], "ingress", g.watch),
            _rule(f"{user}/see-tokens", ["liveliness_token"], "egress", seen),
        ]
        mine = [r for r in mine if r is not None]
        rules += mine
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "subjects": [user], "rules": [r["id"] for r in mine]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def auth_section(dictionary_file: str | Path) -> dict:
    """The router's ``transport`` section: user/password authentication against the file."""
    return {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}}


def access_sections(run: str, graph: Graph, mode: str, dictionary_file: str | Path) -> dict:
    """The router config sections ``transport`` (usrpwd) and ``access_control`` of a run."""
    return {
        "transport": auth_section(dictionary_file),
        "access_control": access_control(run, graph, mode),
    }


# ---------------------------------------------------------------------- credentials


def new_credentials(names: Iterable[str]) -> dict[str, str]:
    """A fresh random password (``secrets``, 192 bits, no ``:``) for every user name."""
    out = {}
    for name in names:
        if not name or ":" in name or "\n" in name:
            raise ValueError(f"invalid user name {name!r}")
        out[name] = secrets.token_urlsafe(24)
    return out


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by the owner only (0600, also if it existed),
    atomically."""
    atomic_write(path, text.encode(), mode=PRIVATE_FILE)


def write_user_credentials(
    directory: Path, user: str, password: str, root_ca: str | None = None
) -> Path:
    """Write ``directory/<user>.json`` (directory 0700, file 0600); return its path.

    ``root_ca``: the path of the run's CA certificate (for ``tls/`` endpoints), best relative
    to ``directory`` (e.g. ``ca.pem`` next to the file): :func:`load_credentials` resolves it
    against the file's directory, so the directory can be copied or mounted anywhere.
    """
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    path = credentials_file(directory, user)
    data = {"user": user, "password": password}
    if root_ca is not None:
        data[ROOT_CA_KEY] = str(root_ca)
    _write_private(path, json.dumps(data) + "\n")
    return path


def write_credentials(
    directory: Path, credentials: Mapping[str, str], root_ca: str | None = None
) -> Path:
    """Write the router's dictionary file and one ``<user>.json`` per user into ``directory``
    (mode 0700; files 0600; ``root_ca`` as in :func:`write_user_credentials`); return the
    dictionary file's path."""
    for user, password in credentials.items():
        write_user_credentials(directory, user, password, root_ca)
    return write_dictionary(directory, credentials)


def write_dictionary(directory: Path, credentials: Mapping[str, str]) -> Path:
    """Write only the router's dictionary file ``directory/passwords.txt`` (directory 0700,
    file 0600); return its path."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    passwords = directory / PASSWORDS_FILE
    _write_private(passwords, "".join(f"{u}:{p}\n" for u, p in credentials.items()))
    return passwords


def credentials_file(directory: Path, user: str) -> Path:
    """The credentials file of ``user`` in a directory written by :func:`write_credentials`."""
    return directory / f"{user}.json"


def load_credentials(path: str | Path) -> dict[str, str]:
    """``{"user": ..., "password": ...}`` from a credentials file (for ``Bus.client``), with
    ``"root_ca"`` (an absolute path) if the file names the run's CA certificate."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read credentials file {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or not all(
        isinstance(data.get(k), str) and data.get(k) for k in ("user", "password")
    ):
        raise ValueError(f"{path}: expected a JSON object with 'user' and 'password' strings")
    out = {"user": data["user"], "password": data["password"]}
    ca = data.get(ROOT_CA_KEY)
    if ca is not None:
        if not isinstance(ca, str) or not ca:
            raise ValueError(f"{path}: {ROOT_CA_KEY!r} must be a path")
        out["root_ca"] = str((path.parent / ca).resolve())  # relative: next to the file
    return out


def credentials_from_env() -> dict[str, str]:
    """The credentials named by ``$MATRPO_CREDENTIALS``, or ``{}`` (no authentication)."""
    path = os.environ.get(CREDENTIALS_ENV)
    return load_credentials(path) if path else {}
