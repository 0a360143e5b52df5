"""Control messages whose sender the router vouches for: fatal errors on ``ctl/error/<source>``.

Every process may put only its own error key (bus.access), so the key names who reported an
error; a payload that names anyone else is a counted drop, never a stop.
"""

from __future__ import annotations

from bus.keys import error_source
from bus.schemas import SENDER, VALUE, CtlMsg, DecodeError, DropCounter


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
