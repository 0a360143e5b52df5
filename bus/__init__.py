"""The wire: Zenoh session config, key expressions, message schemas and the session wrapper.

The only package of the project that imports zenoh or msgpack.
"""

from bus.config import DEFAULT_ENDPOINT, client_config, router_config
from bus.keys import (
    action_key,
    alive_key,
    all_action_keys,
    all_alive_keys,
    all_error_keys,
    all_keys,
    ctl_key,
    error_key,
    error_source,
    kx_key,
    link_key,
    obs_key,
    prefix,
    scale_key,
    validate_run,
)
from bus.schemas import (
    REASONS,
    SCHEMA_VERSION,
    ActionMsg,
    CtlMsg,
    DecodeError,
    DropCounter,
    KxMsg,
    LinkMsg,
    Message,
    ObsMsg,
    ScaleMsg,
    decode,
    encode,
)
from bus.session import Bus

__all__ = [
    "DEFAULT_ENDPOINT",
    "REASONS",
    "SCHEMA_VERSION",
    "ActionMsg",
    "Bus",
    "CtlMsg",
    "DecodeError",
    "DropCounter",
    "KxMsg",
    "LinkMsg",
    "Message",
    "ObsMsg",
    "ScaleMsg",
    "action_key",
    "alive_key",
    "all_action_keys",
    "all_alive_keys",
    "all_keys",
    "client_config",
    "all_error_keys",
    "ctl_key",
    "error_key",
    "error_source",
    "decode",
    "encode",
    "kx_key",
    "link_key",
    "obs_key",
    "prefix",
    "router_config",
    "scale_key",
    "validate_run",
]
