"""Key expressions of a run, all under the prefix ``matrpo/<run>/``.

=========================================  ======================================
key                                        traffic
=========================================  ======================================
``matrpo/<run>/env/obs/<q>``               env server -> agent q (ObsMsg)
``matrpo/<run>/agent/<q>/action``          agent q -> env server (ActionMsg)
``matrpo/<run>/link/<i>-<j>/<sender>``     agent sender -> its neighbour on (i, j)
``matrpo/<run>/kx/<sender>``               public key of the secure sum (KxMsg)
``matrpo/<run>/scale/<sender>``            masked share of the secure sum (ScaleMsg)
``matrpo/<run>/ctl/<name>``                control (CtlMsg), no private data
``matrpo/<run>/alive/<role>/<id>``         liveliness tokens
=========================================  ======================================
"""

from __future__ import annotations

import re

ROOT = "matrpo"

_ID_RE = re.compile(r"[A-Za-z0-9_.\-]+")


def _check_chunk(what: str, value: object) -> str:
    """Return ``value`` as a key chunk; raise ValueError unless it is a plain, safe name.

    Allowed: letters, digits, ``_``, ``.``, ``-``. Forbidden in particular are the key-expression
    separators and wildcards ``/ * $ # ?`` and whitespace.
    """
    text = str(value)
    if isinstance(value, bool) or not _ID_RE.fullmatch(text) or text in (".", ".."):
        raise ValueError(
            f"invalid {what} {value!r}: use letters, digits, '_', '.', '-' "
            "(no '/', '*', '$', '#', '?', spaces)"
        )
    return text


def _check_index(what: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"invalid {what} {value!r}: must be a non-negative int")
    return value


def validate_run(run: str) -> str:
    """Return ``run`` if it is a valid run id, else raise ValueError."""
    if not isinstance(run, str):
        raise ValueError(f"run id must be a str, got {run!r}")
    return _check_chunk("run id", run)


def prefix(run: str) -> str:
    """``matrpo/<run>``: the run's key prefix (no trailing slash)."""
    return f"{ROOT}/{validate_run(run)}"


def all_keys(run: str) -> str:
    """``matrpo/<run>/**``: every key of the run (for listeners and access policies)."""
    return f"{prefix(run)}/**"


def obs_key(run: str, q: int) -> str:
    """``matrpo/<run>/env/obs/<q>``: observation stream of agent q."""
    return f"{prefix(run)}/env/obs/{_check_index('agent id', q)}"


def action_key(run: str, q: int) -> str:
    """``matrpo/<run>/agent/<q>/action``: actions of agent q."""
    return f"{prefix(run)}/agent/{_check_index('agent id', q)}/action"


def all_action_keys(run: str) -> str:
    """``matrpo/<run>/agent/*/action``: every agent's actions (the env server subscribes)."""
    return f"{prefix(run)}/agent/*/action"


def link_key(run: str, i: int, j: int, sender: int) -> str:
    """``matrpo/<run>/link/<i>-<j>/<sender>``: what ``sender`` sends on link (i, j), i < j."""
    _check_index("node", i)
    _check_index("node", j)
    if i >= j:
        raise ValueError(f"link ({i}, {j}) must be written with i < j")
    if sender not in (i, j):
        raise ValueError(f"sender {sender!r} is not an endpoint of link ({i}, {j})")
    return f"{prefix(run)}/link/{i}-{j}/{sender}"


def kx_key(run: str, sender: int) -> str:
    """``matrpo/<run>/kx/<sender>``: agent sender's public key for the secure sum (once a run)."""
    return f"{prefix(run)}/kx/{_check_index('agent id', sender)}"


def scale_key(run: str, sender: int) -> str:
    """``matrpo/<run>/scale/<sender>``: agent sender's masked share of the secure sum (common
    advantage scale), read by every other agent."""
    return f"{prefix(run)}/scale/{_check_index('agent id', sender)}"


def ctl_key(run: str, name: str) -> str:
    """``matrpo/<run>/ctl/<name>``: a control channel (e.g. ``start``, ``stop``, ``status``)."""
    return f"{prefix(run)}/ctl/{_check_chunk('control name', name)}"


def error_key(run: str, source: str) -> str:
    """``matrpo/<run>/ctl/error/<source>``: a fatal error reported by process ``source`` (``env``,
    ``agent_<q>``, ``central``). Each process may put only its own (the access policy), so the
    key, not the payload, says who reported it."""
    return f"{prefix(run)}/ctl/error/{_check_chunk('error source', source)}"


def all_error_keys(run: str) -> str:
    """``matrpo/<run>/ctl/error/*``: every process's error key (every process subscribes)."""
    return f"{prefix(run)}/ctl/error/*"


def error_source(key: str) -> str:
    """The reporting process of an :func:`error_key` (its last chunk)."""
    return key.rsplit("/", 1)[-1]


def alive_key(run: str, role: str, id: int | str) -> str:
    """``matrpo/<run>/alive/<role>/<id>``: liveliness token of one process."""
    return f"{prefix(run)}/alive/{_check_chunk('role', role)}/{_check_chunk('id', id)}"


def all_alive_keys(run: str, role: str | None = None) -> str:
    """``matrpo/<run>/alive/**`` or ``matrpo/<run>/alive/<role>/*``."""
    if role is None:
        return f"{prefix(run)}/alive/**"
    return f"{prefix(run)}/alive/{_check_chunk('role', role)}/*"
