"""Control messages whose sender the router vouches for: fatal errors on ``ctl/error/<source>``.

Every process may put only its own error key (bus.access), so the key names who reported an
error; a payload that names anyone else is a counted drop, never a stop.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from bus.keys import error_source
from bus.schemas import SENDER, VALUE, CtlMsg, DecodeError, DropCounter

if TYPE_CHECKING:
    from bus.session import Bus


def read_error(drops: DropCounter, key: str, payload: bytes) -> CtlMsg | None:
    """The fatal error a peer reported on ``key`` (an :func:`~bus.keys.error_key`), or None,
    with a counted drop, unless it is a well-formed ``error`` naming the key's own source."""
    msg = drops.decode(payload, CtlMsg, key)
    if msg is None:
        return None
    if msg.op != "error":
        drops.drop(DecodeError(VALUE, f"op {msg.op!r} on an error key"), key)
        return None
    if msg.source != error_source(key):
        drops.drop(DecodeError(SENDER, f"source {msg.source!r} on {error_source(key)}'s key"), key)
        return None
    return msg


def peer_error(bus: Bus, sub: str, drops: DropCounter, own: str) -> CtlMsg | None:
    """The first error a peer reported among the messages waiting on subscription ``sub``
    (:func:`~bus.keys.all_error_keys`), or None; reads without waiting. ``own``'s reports (its
    own error key, echoed back) are skipped; bad ones are counted drops (:func:`read_error`)."""
    while (item := bus.recv(sub, timeout=0)) is not None:
        if error_source(item[0]) == own:
            continue
        msg = read_error(drops, *item)
        if msg is not None:
            return msg
    return None
