"""The secure sum of the pooled advantage scale: from its messages every agent learns Σ_q s_q
and nothing else (the link messages are another matter: docs/security.md, "What the link
ratios reveal").

Agent q holds s_q = Σ_m (Â^q_m − mean_q)² (a float ≥ 0) and the team needs only the total
(`advantages.common_scale`). Pairwise masks that cancel in the sum (Bonawitz et al., "Practical
Secure Aggregation for Privacy-Preserving Machine Learning", CCS 2017, without the dropout
recovery):

1. **Fixed point.** v_q = round(s_q · 2^FRAC_BITS), an integer in [0, 2^112) for s_q in
   [0, MAX_VALUE = 2^48). Shares live in Z / 2^128 (SHARE_BITS); N ≤ MAX_AGENTS = 2^16 values
   sum to less than 2^128, so the total never wraps. Every s_q ≥ 2^-12 is encoded exactly (a
   float64's last bit is ≥ 2^-64 there); smaller ones are rounded to a multiple of 2^-64
   (absolute error ≤ 2.7e-20). The integer total is exact and the same whatever the order of
   the terms; it goes back to float64 rounded once (`from_fixed`), so the in-process reference
   (`steps.pooled_scale`, through `steps.team_scale` as an agent process) gets the identical
   float.
2. **Key agreement, once per run.** Each agent draws an X25519 key pair and publishes the public
   key (`bus.KxMsg` on `kx/<q>`). Every pair {i, j} of agents (all pairs, not only the links of
   the communication graph: see below) shares secret = X25519(own private, other public).
3. **Masks, per iteration k.** m_{ij,k} = HKDF-SHA256(secret, salt = pk_i ‖ pk_j, info = (run,
   i-j, k)) as a 128-bit integer; the tag key of the pair is HKDF(..., info = (run, i-j)).
4. **One share per agent and iteration.** y_q = v_q + Σ_{p > q} m_{qp,k} − Σ_{p < q} m_{pq,k}
   mod 2^128 (+ at the low end of a pair, − at the high end), published with one HMAC-SHA256 tag
   (16 bytes) per receiver (`bus.ScaleMsg`). Every agent adds all N shares: the masks cancel and
   Σ_q y_q = Σ_q v_q exactly, the same integer at every agent.

What is revealed (docs/security.md, attack 4). The masks of all pairs are uniform and
independent (modelling HKDF as a random function), so the vector of shares is uniform among
the vectors with the right total: for two value vectors with the same total, everything on the
wire has the same distribution. A listener on the whole bus (or the router) learns from the
shares the total only. A curious agent c knows its own masks m_{cp}; with them removed, the
other shares are still masked by the pairs among the other agents, a connected (complete)
graph for N ≥ 3, so c learns Σ_{p≠c} v_p = total − v_c and nothing more; any coalition of up
to N − 2 agents learns only the sum of the others. (Masks on the links of a line or star graph
would not do: the middle agent of a line knows every mask of its two neighbours.) With N = 2
the total less one's own value *is* the other's value: inherent in any sum of two.

The tags authenticate each share to each receiver with the pair's own key (no one but the
sender and that receiver can make it), so a forged or replayed share is dropped, not summed,
also where the router enforces nothing (``--no-auth``). The public keys are authenticated only
by the router's access policy: whoever can put on ``kx/<q>`` first could stand in the middle.
"""

from __future__ import annotations

import hashlib
import hmac
import math
from collections.abc import Iterable, Mapping

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.kdf.hkdf import HKDF
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from bus.schemas import KEY_BYTES, SHARE_BYTES, TAG_BYTES

FRAC_BITS = 64
"""fixed point: v = round(s · 2^FRAC_BITS)."""
VALUE_BITS = 48
"""a value s must be below 2^VALUE_BITS ≈ 2.8e14."""
SHARE_BITS = 8 * SHARE_BYTES
"""128: shares, masks and the total live in Z / 2^SHARE_BITS."""
MODULUS = 1 << SHARE_BITS
MAX_VALUE = float(1 << VALUE_BITS)
MAX_AGENTS = 1 << (SHARE_BITS - FRAC_BITS - VALUE_BITS)
"""2^16: so many values below MAX_VALUE sum to less than 2^SHARE_BITS (no wrap-around)."""
CONTEXT = b"matrpo secure sum v1"
"""domain separation of every derivation (a later protocol version changes it)."""


class InvalidKey(ValueError):
    """A peer's public key that gives no usable shared secret (a low-order point, a copy)."""


# ------------------------------------------------------------------ fixed point


def to_fixed(value: float) -> int:
    """round(value · 2^FRAC_BITS) for value in [0, MAX_VALUE); ValueError outside."""
    s = float(value)
    if not (math.isfinite(s) and 0.0 <= s < MAX_VALUE):
        raise ValueError(
            f"secure sum: value {value!r} outside [0, 2^{VALUE_BITS} = {MAX_VALUE:.4g}): "
            "Σ(centred Â)² of one agent must be finite, non-negative and below that"
        )
    return round(math.ldexp(s, FRAC_BITS))  # exact scaling; round() of a float is an exact int


def from_fixed(total: int) -> float:
    """The float64 nearest to total / 2^FRAC_BITS (total in [0, 2^SHARE_BITS))."""
    if not 0 <= total < MODULUS:
        raise ValueError(f"secure sum: total {total} outside [0, 2^{SHARE_BITS})")
    return math.ldexp(float(total), -FRAC_BITS)  # int -> float rounds once; the scaling is exact


def fixed_total(values: Iterable[float]) -> int:
    """Σ to_fixed(value): the exact integer total every agent of the secure sum gets."""
    values = list(values)
    if len(values) > MAX_AGENTS:
        raise ValueError(f"secure sum: {len(values)} values, at most {MAX_AGENTS}")
    return sum(to_fixed(v) for v in values)


def implausible_total(total: int, own: int, n_agents: int) -> str | None:
    """None if `total` (the sum of the N shares) is one that honest values can produce given
    this agent's own fixed-point value `own`, else why not. Every value is ≥ 0 and below
    2^(FRAC_BITS + VALUE_BITS), so an honest total lies in [own, N · 2^(FRAC_BITS + VALUE_BITS)).
    (An inflated total inside that range cannot be told from the truth: docs/security.md.)"""
    if total < own:
        return (
            f"total {from_fixed(total):.6g} is below this agent's own value {from_fixed(own):.6g}"
        )
    if total >= n_agents << (FRAC_BITS + VALUE_BITS):
        return (
            f"total {from_fixed(total):.6g} exceeds what {n_agents} values below "
            f"{MAX_VALUE:.4g} can sum to"
        )
    return None


# ------------------------------------------------------------------ masks


def pair(i: int, j: int) -> tuple[int, int]:
    """The pair {i, j} as (low, high)."""
    if i == j:
        raise ValueError(f"a pair needs two agents, got {i} twice")
    return (i, j) if i < j else (j, i)


def mask_sign(edge: tuple[int, int], q: int) -> int:
    """+1 at the low end of a pair, −1 at the high end: the two masks cancel in the sum."""
    return 1 if q == edge[0] else -1


def mask_share(
    value: int, q: int, masks: Mapping[tuple[int, int], int], modulus: int = MODULUS
) -> int:
    """y_q = value + Σ_{pairs e ∋ q} sign_e(q) · m_e  (mod modulus)."""
    return (value + sum(mask_sign(e, q) * m for e, m in masks.items())) % modulus


def combine(shares: Iterable[int], modulus: int = MODULUS) -> int:
    """Σ_q y_q mod modulus: the total, once every agent's share is in."""
    return sum(shares) % modulus


def _hkdf(secret: bytes, salt: bytes, info: bytes, length: int) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=length, salt=salt, info=info).derive(secret)


def _info(kind: str, run: str, edge: tuple[int, int], *more: object) -> bytes:
    # the run id is a key chunk (letters, digits, _ . -): no '|', so the encoding is unambiguous
    parts = [kind, run, f"{edge[0]}-{edge[1]}", *map(str, more)]
    return CONTEXT + b"|" + "|".join(parts).encode()


def public_bytes(key: X25519PrivateKey) -> bytes:
    """The 32 raw bytes of the key's public half (what travels)."""
    return key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)


class PairKey:
    """What both ends of one pair {i, j} derive from their X25519 exchange."""

    def __init__(self, run: str, edge: tuple[int, int], secret: bytes, salt: bytes) -> None:
        self.run, self.edge = run, edge
        self._secret, self._salt = secret, salt
        self._tag_key = _hkdf(secret, salt, _info("tag", run, edge), 32)

    def mask(self, k: int) -> int:
        """m_{e,k}: the pair's 128-bit mask of iteration k."""
        raw = _hkdf(self._secret, self._salt, _info("mask", self.run, self.edge, k), SHARE_BYTES)
        return int.from_bytes(raw, "little")

    def tag(self, k: int, sender: int, receiver: int, share: bytes) -> bytes:
        """HMAC-SHA256 of (run, k, sender → receiver, share) under the pair's tag key."""
        msg = _info("share", self.run, self.edge, k, f"{sender}>{receiver}") + b"|" + share
        return hmac.new(self._tag_key, msg, hashlib.sha256).digest()[:TAG_BYTES]


def pair_key(
    run: str, own: int, private: X25519PrivateKey, other: int, other_public: bytes
) -> PairKey:
    """The pair key of agents `own` and `other` from own's private key and other's public key;
    InvalidKey for a key that is not a point of the curve's prime-order group (a zero shared
    secret) or not 32 bytes."""
    mine = public_bytes(private)
    if len(other_public) != KEY_BYTES:
        raise InvalidKey(f"public key of {len(other_public)} bytes, expected {KEY_BYTES}")
    if other_public == mine:
        raise InvalidKey("public key equal to this agent's own")
    try:
        secret = private.exchange(X25519PublicKey.from_public_bytes(other_public))
    except ValueError as err:  # OpenSSL refuses a low-order point (all-zero shared secret)
        raise InvalidKey(f"not a usable X25519 public key ({err})") from None
    if not any(secret):  # belt and braces: never mask with a secret everyone knows
        raise InvalidKey("the shared secret is zero")
    edge = pair(own, other)
    keys = {own: mine, other: other_public}
    return PairKey(run, edge, secret, keys[edge[0]] + keys[edge[1]])


class SecureSum:
    """One agent's end of the secure sum: its key pair, and the pair keys with its peers.

    `peers`: the agents it masks with (default: every other agent of 0..n−1; the tests use
    other graphs to show why). Use: publish `public_key`, `add_peer` every peer's, then per
    iteration `share` (publish it with its tags), `check` every other share, `total`."""

    def __init__(
        self,
        run: str,
        q: int,
        n: int,
        private_key: X25519PrivateKey | None = None,
        peers: Iterable[int] | None = None,
    ) -> None:
        if not 1 <= n <= MAX_AGENTS or not 0 <= q < n:
            raise ValueError(f"secure sum: agent {q} of {n} (at most {MAX_AGENTS} agents)")
        self.run, self.q, self.n = run, q, n
        self._private = X25519PrivateKey.generate() if private_key is None else private_key
        self.public_key = public_bytes(self._private)
        self.peers = sorted(set(range(n) if peers is None else peers) - {q})
        self.keys: dict[int, PairKey] = {}
        self._publics: dict[int, bytes] = {}

    def add_peer(self, p: int, public_key: bytes) -> None:
        """Agree on the pair key with agent p from its public key (InvalidKey if unusable)."""
        if p not in self.peers:
            raise ValueError(f"agent {p} is not a peer of agent {self.q}")
        if any(public_key == k for o, k in self._publics.items() if o != p):
            raise InvalidKey("public key already used by another agent")
        self.keys[p] = pair_key(self.run, self.q, self._private, p, public_key)
        self._publics[p] = public_key

    @property
    def ready(self) -> bool:
        """True once every peer's key is in."""
        return len(self.keys) == len(self.peers)

    def masks(self, k: int) -> dict[tuple[int, int], int]:
        """This agent's pair masks of iteration k."""
        return {key.edge: key.mask(k) for key in self.keys.values()}

    def share(self, k: int, value: float) -> tuple[int, bytes, list[bytes]]:
        """(own fixed-point value, share y_q as SHARE_BYTES little-endian bytes, per receiver
        0..n−1 its tag (TAG_BYTES; zeros for this agent itself and for a non-peer))."""
        if not self.ready:
            raise RuntimeError(f"agent {self.q}: secure sum before every peer's key is in")
        own = to_fixed(value)
        share = mask_share(own, self.q, self.masks(k)).to_bytes(SHARE_BYTES, "little")
        tags = [bytes(TAG_BYTES)] * self.n
        for p, key in self.keys.items():
            tags[p] = key.tag(k, self.q, p, share)
        return own, share, tags

    def check(self, k: int, sender: int, share: bytes, tag: bytes) -> str | None:
        """None if `tag` authenticates `share` as sender's of iteration k to this agent, else
        why not."""
        if len(share) != SHARE_BYTES:
            return f"share of {len(share)} bytes, expected {SHARE_BYTES}"
        key = self.keys.get(sender)
        if key is None:
            return f"agent {sender} is not a peer of agent {self.q}"
        if not hmac.compare_digest(key.tag(k, sender, self.q, share), bytes(tag)):
            return (
                f"its authentication tag does not verify (not agent {sender}'s share of "
                f"iteration {k} for agent {self.q})"
            )
        return None

    @staticmethod
    def total(shares: Iterable[bytes]) -> int:
        """Σ y mod 2^SHARE_BITS over every agent's share (own included): Σ_q v_q."""
        return combine(int.from_bytes(s, "little") for s in shares)
