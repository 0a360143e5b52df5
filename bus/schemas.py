"""Versioned wire messages, their msgpack encoding and strict validation.

Every message is a msgpack map ``{"v": SCHEMA_VERSION, "kind": <kind>, <fields>...}``. Arrays
travel as ``{"dtype": "<f4", "shape": [..], "data": <raw little-endian bytes>}`` (never pickle)
and decode with ``np.frombuffer(...).copy()``.

:func:`decode` raises :class:`DecodeError` with a stable ``reason`` for anything malformed;
:class:`DropCounter` turns such errors into a counted, logged drop so that a process never
crashes on bad input.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field, fields
from numbers import Integral, Real
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

log = logging.getLogger("bus")

SCHEMA_VERSION = 3
"""2: ObsMsg and ActionMsg carry `chunk` (the pipelined rollout). 3: the secure sum of the
advantage scale: KxMsg, and ScaleMsg carries a masked share and its tags (no running sum)."""

# Stable drop reasons (DecodeError.reason).
GARBAGE = "garbage"  # not msgpack, or not a map
VERSION = "version"  # missing or wrong schema version
KIND = "kind"  # wrong or unknown message kind
MISSING_FIELD = "missing_field"
EXTRA_FIELD = "extra_field"
TYPE = "type"  # a field of the wrong type (e.g. str for int, malformed array record)
DTYPE = "dtype"
SHAPE = "shape"
NON_FINITE = "non_finite"
SENDER = "sender"  # sender not allowed (or not an endpoint of the link)
STALE = "stale"  # iteration/activation/step not the one expected
VALUE = "value"  # a value out of range (negative index, unknown control op, ...)
OVERFLOW = "overflow"  # not decoded: the subscriber's queue was full (bus.session)

REASONS = (
    GARBAGE,
    VERSION,
    KIND,
    MISSING_FIELD,
    EXTRA_FIELD,
    TYPE,
    DTYPE,
    SHAPE,
    NON_FINITE,
    SENDER,
    STALE,
    VALUE,
    OVERFLOW,
)


class DecodeError(ValueError):
    """A message failed validation; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


# --------------------------------------------------------------------------- field specs


class _Spec:
    """How one field is checked at construction, written to and read from the wire."""

    def coerce(self, name: str, value: Any) -> Any:
        """Normalise a value given to a constructor (lenient; raises DecodeError)."""
        raise NotImplementedError

    def to_wire(self, value: Any) -> Any:
        return value

    def from_wire(self, name: str, raw: Any) -> Any:
        """Strictly check a raw msgpack value (raises DecodeError)."""
        return self.coerce(name, raw)


class _Int(_Spec):
    def __init__(self, minimum: int | None = 0) -> None:
        self.minimum = minimum

    def coerce(self, name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, Integral):
            raise DecodeError(TYPE, f"{name} must be an int, got {type(value).__name__}")
        value = int(value)
        if self.minimum is not None and value < self.minimum:
            raise DecodeError(VALUE, f"{name} = {value} < {self.minimum}")
        return value


class _Float(_Spec):
    def coerce(self, name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, Real):
            raise DecodeError(TYPE, f"{name} must be a float, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise DecodeError(NON_FINITE, f"{name} = {value}")
        return value

    def from_wire(self, name: str, raw: Any) -> float:
        if not isinstance(raw, float):  # msgpack float64 only; ints are a schema violation
            raise DecodeError(TYPE, f"{name} must be a float64, got {type(raw).__name__}")
        return self.coerce(name, raw)


class _Str(_Spec):
    def coerce(self, name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise DecodeError(TYPE, f"{name} must be a str, got {type(value).__name__}")
        return value


class _Edge(_Spec):
    def coerce(self, name: str, value: Any) -> tuple[int, int]:
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise DecodeError(TYPE, f"{name} must be a pair (i, j)")
        i, j = (_Int().coerce(name, x) for x in value)
        if i >= j:
            raise DecodeError(VALUE, f"{name} = ({i}, {j}) must have i < j")
        return (i, j)

    def to_wire(self, value: tuple[int, int]) -> list[int]:
        return list(value)


def _check_json(name: str, value: Any, depth: int = 0) -> Any:
    """Check a plain JSON value (None, bool, int, finite float, str, list, str-keyed dict)."""
    if depth > 32:
        raise DecodeError(VALUE, f"{name} nests too deeply")
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, Integral):
        return int(value)
    if isinstance(value, Real):
        return _Float().coerce(name, value)
    if isinstance(value, list | tuple):
        return [_check_json(name, v, depth + 1) for v in value]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise DecodeError(TYPE, f"{name} has a non-str key {k!r}")
            out[k] = _check_json(name, v, depth + 1)
        return out
    raise DecodeError(TYPE, f"{name} holds a non-JSON value of type {type(value).__name__}")


class _Json(_Spec):
    def coerce(self, name: str, value: Any) -> dict:
        if not isinstance(value, Mapping):
            raise DecodeError(TYPE, f"{name} must be a map")
        return _check_json(name, value)


class _Array(_Spec):
    """A numpy array of a fixed little-endian dtype and number of dimensions."""

    def __init__(self, dtype: str, ndim: int) -> None:
        self.dtype = np.dtype(dtype)
        self.ndim = ndim

    def _finite(self, name: str, arr: np.ndarray) -> np.ndarray:
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise DecodeError(NON_FINITE, f"{name} holds NaN or inf")
        return arr

    def _check_ndim(self, name: str, shape: tuple[int, ...]) -> None:
        if len(shape) != self.ndim:
            raise DecodeError(SHAPE, f"{name} must have {self.ndim} dimensions, got {shape}")

    def coerce(self, name: str, value: Any) -> np.ndarray:
        arr = np.asarray(value)
        if arr.dtype == object or not np.can_cast(arr.dtype, self.dtype, casting="same_kind"):
            raise DecodeError(DTYPE, f"{name} must be {self.dtype}, got {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=self.dtype)
        self._check_ndim(name, arr.shape)
        return self._finite(name, arr)

    def to_wire(self, value: np.ndarray) -> dict:
        return {"dtype": self.dtype.str, "shape": list(value.shape), "data": value.tobytes()}

    def from_wire(self, name: str, raw: Any) -> np.ndarray:
        if not isinstance(raw, dict) or set(raw) != {"dtype", "shape", "data"}:
            raise DecodeError(TYPE, f"{name} must be an array record {{dtype, shape, data}}")
        if raw["dtype"] != self.dtype.str:
            raise DecodeError(DTYPE, f"{name} must be {self.dtype.str}, got {raw['dtype']!r}")
        shape = raw["shape"]
        if not isinstance(shape, list) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
        ):
            raise DecodeError(SHAPE, f"{name} has a malformed shape {shape!r}")
        self._check_ndim(name, tuple(shape))
        data = raw["data"]
        if not isinstance(data, bytes):
            raise DecodeError(TYPE, f"{name} data must be bytes")
        n = math.prod(shape)
        if len(data) != n * self.dtype.itemsize:
            raise DecodeError(
                SHAPE, f"{name}: {len(data)} bytes do not hold shape {shape} of {self.dtype.str}"
            )
        arr = np.frombuffer(data, dtype=self.dtype).reshape(shape).copy()
        return self._finite(name, arr)


class _Actions(_Spec):
    """Actions: int64 choices (discrete action spaces) with ``ndim`` dimensions, or float32
    vectors (box action spaces) with one more; which one a receiver expects it checks itself
    (``decode(..., dtype=...)``)."""

    def __init__(self, ndim: int) -> None:
        self.choices = _Array("<i8", ndim)
        self.vectors = _Array("<f4", ndim + 1)

    def _kind(self, dtype: Any) -> _Array:
        return self.vectors if np.dtype(dtype).kind == "f" else self.choices

    def coerce(self, name: str, value: Any) -> np.ndarray:
        return self._kind(np.asarray(value).dtype).coerce(name, value)

    def to_wire(self, value: np.ndarray) -> dict:
        return self._kind(value.dtype).to_wire(value)

    def from_wire(self, name: str, raw: Any) -> np.ndarray:
        dtype = raw.get("dtype") if isinstance(raw, dict) else None
        kind = self.vectors if dtype == self.vectors.dtype.str else self.choices
        return kind.from_wire(name, raw)


# --------------------------------------------------------------------------- messages


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))
    return a == b


class Message:
    """Base of all wire messages: a frozen dataclass with a field spec per field."""

    KIND: ClassVar[str]
    SPEC: ClassVar[dict[str, _Spec]]

    def __post_init__(self) -> None:
        for name, spec in self.SPEC.items():
            object.__setattr__(self, name, spec.coerce(name, getattr(self, name)))
        self._check()

    def _check(self) -> None:
        """Cross-field consistency (raises DecodeError)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))

    __hash__ = None  # type: ignore[assignment]  # arrays inside: not hashable

    def to_dict(self) -> dict:
        """The wire map (before msgpack)."""
        out: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": self.KIND}
        for name, spec in self.SPEC.items():
            out[name] = spec.to_wire(getattr(self, name))
        return out

    def encode(self) -> bytes:
        """msgpack bytes of this message."""
        return msgpack.packb(self.to_dict(), use_bin_type=True)

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> Message:
        """Strictly build a message from a wire map whose version and kind were checked."""
        names = set(cls.SPEC)
        present = set(raw) - {"v", "kind"}
        missing = names - present
        if missing:
            raise DecodeError(MISSING_FIELD, f"{cls.KIND}: missing {sorted(missing)}")
        extra = present - names
        if extra:
            raise DecodeError(EXTRA_FIELD, f"{cls.KIND}: unexpected {sorted(map(str, extra))}")
        values = {name: spec.from_wire(name, raw[name]) for name, spec in cls.SPEC.items()}
        return cls(**values)

    @classmethod
    def decode(cls: type[M], payload: bytes, **kwargs: Any) -> M:
        """Shorthand for :func:`decode` ``(payload, cls, **kwargs)``."""
        return decode(payload, cls, **kwargs)


M = TypeVar("M", bound=Message)


def _check_shape(name: str, arr: np.ndarray, expected: tuple[int, ...]) -> None:
    if len(expected) != arr.ndim or any(
        e is not None and e != d for e, d in zip(expected, arr.shape, strict=False)
    ):
        raise DecodeError(SHAPE, f"{name} has shape {arr.shape}, expected {tuple(expected)}")


@dataclass(frozen=True, eq=False)
class ObsMsg(Message):
    """Env server -> agent q only: q's own view of one step of B parallel episodes.

    ``final_obs`` is the observation reached before an auto-reset (for bootstrapping
    truncated episodes); ``last_action`` is the joint action of the previous step: int64
    (B, N) choices, -1 at episode start, or, for box action spaces, float32 (B, N, d) vectors,
    0 at episode start. ``terminated``/``truncated`` are agent q's own flags.
    """

    iteration: int
    step: int
    obs: np.ndarray  # float32 (B, obs_dim)
    reward: np.ndarray  # float32 (B,)
    terminated: np.ndarray  # bool (B,)
    truncated: np.ndarray  # bool (B,)
    final_obs: np.ndarray  # float32 (B, obs_dim)
    last_action: np.ndarray  # int64 (B, N), or float32 (B, N, d)
    chunk: int = 0
    """which of the C rollout chunks these B/C episodes are (RunConfig.rollout_chunks)."""

    KIND: ClassVar[str] = "obs"
    SPEC: ClassVar[dict[str, _Spec]] = {
        "iteration": _Int(),
        "step": _Int(),
        "obs": _Array("<f4", 2),
        "reward": _Array("<f4", 1),
        "terminated": _Array("|b1", 1),
        "truncated": _Array("|b1", 1),
        "final_obs": _Array("<f4", 2),
        "last_action": _Actions(2),
        "chunk": _Int(),
    }

    def _check(self) -> None:
        b = self.obs.shape[0]
        if self.final_obs.shape != self.obs.shape:
            raise DecodeError(SHAPE, f"final_obs {self.final_obs.shape} != obs {self.obs.shape}")
        for name in ("reward", "terminated", "truncated", "last_action"):
            if getattr(self, name).shape[0] != b:
                raise DecodeError(SHAPE, f"{name} does not have B = {b} rows")
        if self.last_action.dtype.kind == "i" and np.any(self.last_action < -1):
            raise DecodeError(VALUE, "last_action below -1")


@dataclass(frozen=True, eq=False)
class ActionMsg(Message):
    """Agent ``sender`` -> env server: its actions for B parallel episodes at ``step``: int64
    (B,) choices, or float32 (B, d) vectors for a box action space."""

    iteration: int
    step: int
    sender: int
    action: np.ndarray  # int64 (B,), or float32 (B, d)
    chunk: int = 0
    """the rollout chunk of the observation these actions answer."""

    KIND: ClassVar[str] = "action"
    SPEC: ClassVar[dict[str, _Spec]] = {
        "iteration": _Int(),
        "step": _Int(),
        "sender": _Int(),
        "action": _Actions(1),
        "chunk": _Int(),
    }

    def _check(self) -> None:
        if self.action.dtype.kind == "i" and np.any(self.action < 0):
            raise DecodeError(VALUE, "negative action")


@dataclass(frozen=True, eq=False)
class LinkMsg(Message):
    """One ADMM exchange on link ``edge`` at ``activation``: the sender's signed log-ratios.

    Only r (N x M) travels; y is identical on both ends of the link and never sent.
    """

    iteration: int
    activation: int
    sender: int
    edge: tuple[int, int]
    r: np.ndarray  # float32 (N, M)

    KIND: ClassVar[str] = "link"
    SPEC: ClassVar[dict[str, _Spec]] = {
        "iteration": _Int(),
        "activation": _Int(),
        "sender": _Int(),
        "edge": _Edge(),
        "r": _Array("<f4", 2),
    }

    def _check(self) -> None:
        if self.sender not in self.edge:
            raise DecodeError(SENDER, f"sender {self.sender} is not on edge {self.edge}")


SHARE_BYTES = 16
"""a masked share of the secure sum: an integer mod 2^128, little-endian (agent_node.secure_sum)."""
TAG_BYTES = 16
"""one receiver's authentication tag of a share."""
KEY_BYTES = 32
"""an X25519 public key."""


@dataclass(frozen=True, eq=False)
class KxMsg(Message):
    """Agent ``sender``'s X25519 public key for the secure sum, sent once per run (before the
    first share, of ``iteration``: the first iteration the process runs). Not secret."""

    iteration: int
    sender: int
    public_key: np.ndarray  # uint8 (32,)

    KIND: ClassVar[str] = "kx"
    SPEC: ClassVar[dict[str, _Spec]] = {
        "iteration": _Int(),
        "sender": _Int(),
        "public_key": _Array("|u1", 1),
    }

    def _check(self) -> None:
        _check_shape("public_key", self.public_key, (KEY_BYTES,))


@dataclass(frozen=True, eq=False)
class ScaleMsg(Message):
    """Agent ``sender``'s masked share of the secure sum of iteration ``iteration`` (common
    advantage scale): a uniformly random-looking integer mod 2^128, and per receiver r an
    authentication tag ``tags[r]`` (row ``sender`` unused, zeros)."""

    iteration: int
    sender: int
    share: np.ndarray  # uint8 (16,)
    tags: np.ndarray  # uint8 (N, 16)

    KIND: ClassVar[str] = "scale"
    SPEC: ClassVar[dict[str, _Spec]] = {
        "iteration": _Int(),
        "sender": _Int(),
        "share": _Array("|u1", 1),
        "tags": _Array("|u1", 2),
    }

    def _check(self) -> None:
        _check_shape("share", self.share, (SHARE_BYTES,))
        _check_shape("tags", self.tags, (None, TAG_BYTES))
        if self.sender >= self.tags.shape[0]:
            raise DecodeError(
                SENDER, f"sender {self.sender} has no row in {self.tags.shape[0]} tags"
            )


CTL_OPS: dict[str, dict[str, _Spec]] = {
    "start": {"config": _Json()},
    "stop": {},
    "error": {"reason": _Str()},
    "done": {"iteration": _Int()},
}


@dataclass(frozen=True, eq=False)
class CtlMsg(Message):
    """Control message with no private data; ``body`` depends on ``op``.

    ``start``: ``{"config": <plain JSON dict>}``; ``stop``: ``{}``;
    ``error``: ``{"reason": str}``; ``done``: ``{"iteration": int}``.
    ``source`` names the sending process (e.g. ``"env"``, ``"agent-2"``, ``"launcher"``).
    """

    op: str
    source: str = ""
    body: dict = field(default_factory=dict)

    KIND: ClassVar[str] = "ctl"
    SPEC: ClassVar[dict[str, _Spec]] = {"op": _Str(), "source": _Str(), "body": _Json()}

    def _check(self) -> None:
        if self.op not in CTL_OPS:
            raise DecodeError(VALUE, f"unknown control op {self.op!r}")
        spec = CTL_OPS[self.op]
        if set(self.body) - set(spec):
            raise DecodeError(EXTRA_FIELD, f"ctl {self.op}: unexpected {sorted(self.body)}")
        for name, s in spec.items():
            if name not in self.body:
                raise DecodeError(MISSING_FIELD, f"ctl {self.op}: missing {name!r}")
            s.coerce(name, self.body[name])

    @classmethod
    def start(cls, config: Mapping[str, Any], source: str = "") -> CtlMsg:
        return cls("start", source, {"config": dict(config)})

    @classmethod
    def stop(cls, source: str = "") -> CtlMsg:
        return cls("stop", source, {})

    @classmethod
    def error(cls, reason: str, source: str = "") -> CtlMsg:
        return cls("error", source, {"reason": reason})

    @classmethod
    def done(cls, iteration: int, source: str = "") -> CtlMsg:
        return cls("done", source, {"iteration": iteration})


MESSAGE_TYPES: dict[str, type[Message]] = {
    t.KIND: t for t in (ObsMsg, ActionMsg, LinkMsg, KxMsg, ScaleMsg, CtlMsg)
}


# --------------------------------------------------------------------------- encode / decode


def encode(msg: Message) -> bytes:
    """msgpack bytes of ``msg``."""
    return msg.encode()


def _unpack(payload: Any) -> dict:
    if isinstance(payload, bytearray | memoryview):
        payload = bytes(payload)
    if not isinstance(payload, bytes):
        raise DecodeError(GARBAGE, f"payload must be bytes, got {type(payload).__name__}")
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises many types for garbage; all mean the same
        raise DecodeError(GARBAGE, f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(raw, dict):
        raise DecodeError(GARBAGE, f"not a map but {type(raw).__name__}")
    return raw


def decode(
    payload: bytes,
    expect: type[M],
    *,
    shape: Mapping[str, tuple[int | None, ...]] | None = None,
    senders: Collection[int] | None = None,
    match: Mapping[str, Any] | None = None,
    dtypes: Mapping[str, str] | None = None,
) -> M:
    """Decode and validate ``payload`` as a message of type ``expect``.

    - ``dtypes``: the dtype an array field must have where the schema allows several, e.g.
      ``{"action": "<i8"}`` for a run with discrete actions;
    - ``shape``: expected array shapes by field, ``None`` as a wildcard dimension,
      e.g. ``{"r": (N, M)}`` or ``{"obs": (B, None)}``;
    - ``senders``: allowed values of the message's ``sender`` field;
    - ``match``: required field values, e.g. ``{"iteration": 3, "activation": 7}``; a mismatch
      is reason ``stale``.

    Raises :class:`DecodeError` on any violation.
    """
    raw = _unpack(payload)
    v = raw.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:
        raise DecodeError(VERSION, f"schema version {v!r}, expected {SCHEMA_VERSION}")
    kind = raw.get("kind")
    if kind != expect.KIND:
        raise DecodeError(KIND, f"kind {kind!r}, expected {expect.KIND!r}")
    for name, dtype in (dtypes or {}).items():
        record = raw.get(name)
        if isinstance(record, dict) and record.get("dtype") != np.dtype(dtype).str:
            raise DecodeError(
                DTYPE, f"{name} must be {np.dtype(dtype).str}, got {record.get('dtype')!r}"
            )
    msg = expect.from_dict(raw)
    for name, expected in (shape or {}).items():
        _check_shape(name, getattr(msg, name), tuple(expected))
    if senders is not None:
        sender = getattr(msg, "sender", None)
        if sender not in senders:
            raise DecodeError(SENDER, f"sender {sender!r} not in {sorted(senders)}")
    for name, value in (match or {}).items():
        got = getattr(msg, name)
        if got != value:
            raise DecodeError(STALE, f"{name} = {got!r}, expected {value!r}")
    return msg  # type: ignore[return-value]


DROP_LOG_INTERVAL_S = 10.0
"""After the first WARNING for a (reason, key), at most one summary line per this many seconds."""
MAX_LOGGED_KEYS = 256
"""Distinct (reason, key) pairs a DropCounter tracks by name; any further keys are tracked
together as key ``"*"`` (so a flood of made-up keys can neither grow memory nor the log)."""


class DropCounter:
    """Counts malformed messages per reason, and logs them on logger ``bus``, rate-limited:
    the first drop of each (reason, key) at WARNING, then at most one summary line per
    ``interval_s`` for it (``N more drops of reason R on key K ...``, also at WARNING).

    Counts are always exact (:attr:`counts`, :attr:`total`, :attr:`by_key`); only the log is
    limited. Drops still unreported when traffic stops are summarised by the next drop after
    the interval, or by :meth:`flush`. Thread-safe. Use :meth:`decode` to turn any bad payload
    into ``None`` plus a counted drop.
    """

    def __init__(
        self,
        name: str = "",
        interval_s: float = DROP_LOG_INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.name = name
        self.interval_s = interval_s
        self._clock = clock
        self._counts: Counter[str] = Counter()
        self._by_key: Counter[tuple[str, str]] = Counter()
        # (reason, key) -> [time of the last line, drops since it, latest detail]
        self._pending: dict[tuple[str, str], list] = {}
        self._lock = threading.Lock()

    def drop(self, err: DecodeError, key: str = "") -> None:
        """Count and (rate-limited) log one dropped message."""
        self.count(err.reason, key, str(err))

    def count(self, reason: str, key: str = "", detail: str = "") -> None:
        """Count one drop of ``reason`` on ``key`` (``detail`` for the log)."""
        now = self._clock()
        with self._lock:
            self._counts[reason] += 1
            slot = (reason, key)
            if slot not in self._by_key and len(self._by_key) >= MAX_LOGGED_KEYS:
                slot = (reason, "*")
            self._by_key[slot] += 1
            state = self._pending.get(slot)
            first = state is None
            if first:
                self._pending[slot] = [now, 0, detail]
            else:
                state[1] += 1
                state[2] = detail
            due = self._due(now)
        who = f"{self.name}: " if self.name else ""
        if first:
            log.warning("%sdropped message on %r: %s", who, key, detail or reason)
        self._report(due)

    def _due(self, now: float, force: bool = False) -> list[tuple[str, str, int, float, str]]:
        """Pop the summaries whose interval has passed (all with ``force``); lock held."""
        due = []
        for (reason, key), state in self._pending.items():
            since, n, detail = state
            if n and (force or now - since >= self.interval_s):
                due.append((reason, key, n, now - since, detail))
                state[0], state[1] = now, 0
        return due

    def _report(self, due: list[tuple[str, str, int, float, str]]) -> None:
        who = f"{self.name}: " if self.name else ""
        for reason, key, n, span, detail in due:
            log.warning("%s%d more drops of reason %r on key %r in the last %.0f s (latest: %s)",
                        who, n, reason, key, span, detail or reason)  # fmt: skip

    def flush(self) -> None:
        """Log the summaries of every drop not reported yet (e.g. at exit)."""
        with self._lock:
            due = self._due(self._clock(), force=True)
        self._report(due)

    def decode(self, payload: bytes, expect: type[M], key: str = "", **kwargs: Any) -> M | None:
        """:func:`decode`, but a malformed message is counted, logged and returned as None."""
        try:
            return decode(payload, expect, **kwargs)
        except DecodeError as err:
            self.drop(err, key)
            return None

    @property
    def counts(self) -> dict[str, int]:
        """A copy of the drop counts by reason."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        """Total number of dropped messages."""
        with self._lock:
            return sum(self._counts.values())

    @property
    def by_key(self) -> dict[tuple[str, str], int]:
        """A copy of the drop counts by (reason, key) (keys past MAX_LOGGED_KEYS as ``"*"``)."""
        with self._lock:
            return dict(self._by_key)
