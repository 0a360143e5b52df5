"""The secure sum of the advantage scale (agent_node.secure_sum, docs/security.md attack 4):
fixed point, masks that cancel, key agreement at both ends, authentication tags, and what an
eavesdropper on the whole bus and one curious agent can learn: the total, nothing more. Each
privacy test has a positive control (a leaky variant the same test catches)."""

from __future__ import annotations

import itertools
import math
import random
from collections import Counter
from fractions import Fraction

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey
from scipy import stats

from agent_node import secure_sum
from agent_node.secure_sum import (
    FRAC_BITS,
    MAX_AGENTS,
    MAX_VALUE,
    MODULUS,
    InvalidKey,
    PairKey,
    SecureSum,
    fixed_total,
    from_fixed,
    implausible_total,
    mask_share,
    to_fixed,
)
from agent_node.steps import pooled_scale
from bus import KxMsg, ScaleMsg, decode
from bus.schemas import KEY_BYTES, SHARE_BYTES, TAG_BYTES

RUN = "secure"


def pooled_total(values: list[float]) -> float:
    """The secure sum's total as a float, computed in one place."""
    return from_fixed(fixed_total(values))


def keys_from(rng: np.random.Generator) -> X25519PrivateKey:
    """A fresh X25519 private key from the test's seeded generator (reproducible)."""
    return X25519PrivateKey.from_private_bytes(rng.bytes(32))


def octets(data: bytes) -> np.ndarray:
    return np.frombuffer(data, dtype=np.uint8).copy()


def agents(n: int, rng: np.random.Generator, peers_of=None, k: int = 0) -> list[SecureSum]:
    """n agents' ends after a key exchange over the real KxMsg encoding."""
    ends = [
        SecureSum(RUN, q, n, keys_from(rng), None if peers_of is None else peers_of(q))
        for q in range(n)
    ]
    wire = [KxMsg(k, e.q, octets(e.public_key)).encode() for e in ends]
    for e in ends:
        for p in e.peers:
            e.add_peer(p, decode(wire[p], KxMsg, senders={p}).public_key.tobytes())
    return ends


def one_round(ends: list[SecureSum], values, k: int = 0) -> tuple[list[bytes], list[int]]:
    """Every agent's ScaleMsg payload of iteration k, and the shares a listener decodes."""
    n = len(ends)
    payloads = []
    for e, v in zip(ends, values, strict=True):
        _, share, tags = e.share(k, v)
        tags_arr = octets(b"".join(tags)).reshape(n, TAG_BYTES)
        payloads.append(ScaleMsg(k, e.q, octets(share), tags_arr).encode())
    shares = [
        int.from_bytes(
            decode(p, ScaleMsg, shape={"tags": (n, TAG_BYTES)}).share.tobytes(), "little"
        )
        for p in payloads
    ]
    return payloads, shares


# ------------------------------------------------------------------ fixed point


def test_fixed_point_is_exact_above_2_to_the_minus_12_and_rounds_below():
    rng = random.Random(0)
    for _ in range(2000):
        s = 2.0 ** rng.uniform(-12, 47.99)
        assert from_fixed(to_fixed(s)) == s
    assert to_fixed(0.0) == 0 and to_fixed(-0.0) == 0 and to_fixed(1.0) == 1 << FRAC_BITS
    tiny = 2.0**-70 * 3
    assert to_fixed(tiny) == 0  # below 2^-65: rounds to zero
    assert abs(from_fixed(to_fixed(1e-15)) - 1e-15) <= 2.0 ** -(FRAC_BITS + 1)
    largest = math.nextafter(MAX_VALUE, 0.0)
    assert from_fixed(to_fixed(largest)) == largest
    # MAX_AGENTS of the largest value still fit: the total never wraps around
    assert MAX_AGENTS * to_fixed(largest) < MODULUS


@pytest.mark.parametrize("bad", [-1.0, -1e-300, MAX_VALUE, 1e300, math.inf, -math.inf, math.nan])
def test_values_outside_the_range_are_refused_clearly(bad):
    with pytest.raises(ValueError, match=r"outside \[0, 2\^48"):
        to_fixed(bad)
    with pytest.raises(ValueError, match="outside"):
        pooled_scale([1.0, bad, 2.0], 10)  # the in-process reference refuses it too


def test_the_total_is_the_exact_sum_rounded_once_in_any_order():
    rng = random.Random(1)
    for _ in range(200):
        values = [2.0 ** rng.uniform(-12, 40) for _ in range(rng.randint(2, 7))]
        exact = float(sum(Fraction(v) for v in values))  # correctly rounded exact sum
        assert pooled_total(values) == exact
        for perm in itertools.permutations(values[:4]):
            assert fixed_total(perm) == fixed_total(values[:4])
    # where float addition depends on the order, the secure sum does not
    values = [2.0**47, 2.0**-6, 2.0**-6]  # half an ulp of 2^47 each
    assert (values[0] + values[1]) + values[2] != values[0] + (values[1] + values[2])
    assert pooled_total(values) == pooled_total(values[::-1]) == float(sum(map(Fraction, values)))
    with pytest.raises(ValueError, match="at most"):
        fixed_total([0.0] * (MAX_AGENTS + 1))
    for bad in (-1, MODULUS):
        with pytest.raises(ValueError, match="outside"):
            from_fixed(bad)


def test_implausible_totals():
    own = to_fixed(10.0)
    assert implausible_total(own, own, 3) is None
    assert implausible_total(to_fixed(1e6), own, 3) is None  # inflated: not detectable
    assert "below" in implausible_total(own - 1, own, 3)
    assert implausible_total(0, 0, 3) is None
    ceiling = 3 * to_fixed(math.nextafter(MAX_VALUE, 0.0))
    assert implausible_total(ceiling, own, 3) is None
    assert "exceeds" in implausible_total(3 << (FRAC_BITS + 48), own, 3)
    assert "exceeds" in implausible_total(MODULUS - 1, own, 3)  # a random total, typically


# ------------------------------------------------------------------ masks, keys, tags


@pytest.mark.parametrize("n", [2, 3, 5, 12])
def test_masks_cancel_exactly_and_every_agent_gets_the_same_total(n):
    rng = np.random.default_rng(n)
    ends = agents(n, rng)
    for k in range(3):
        values = [float(v) for v in rng.uniform(0, 1e6, n)] + []
        values[0] = 0.0
        _, shares = one_round(ends, values, k)
        assert sum(shares) % MODULUS == fixed_total(values)
        assert from_fixed(SecureSum.total(s.to_bytes(16, "little") for s in shares)) == (
            pooled_total(values)
        )
        for share, v in zip(shares, values, strict=True):
            assert share != to_fixed(v)  # every share masked


def test_both_ends_of_a_pair_derive_the_same_masks_and_tag_keys():
    rng = np.random.default_rng(7)
    a, b, c = agents(3, rng)
    for k in range(4):
        assert a.keys[1].mask(k) == b.keys[0].mask(k)
        assert b.keys[2].mask(k) == c.keys[1].mask(k)
        share = bytes(range(16))
        assert b.check(k, 0, share, a.keys[1].tag(k, 0, 1, share)) is None
    masks = [a.keys[1].mask(k) for k in range(50)] + [a.keys[2].mask(0), b.keys[2].mask(0)]
    assert len(set(masks)) == len(masks)  # fresh per iteration and per pair
    # another run id, or the same pair with another agent's key, derives other masks
    other_run = SecureSum("other", 0, 3, keys_from(np.random.default_rng(7)))
    other_run.add_peer(1, b.public_key)
    assert other_run.keys[1].mask(0) != a.keys[1].mask(0)
    impostor = SecureSum(RUN, 0, 3, keys_from(np.random.default_rng(99)))
    impostor.add_peer(1, b.public_key)
    assert impostor.keys[1].mask(0) != b.keys[0].mask(0)


def test_a_wrong_public_key_gives_a_wrong_total_and_tags_that_fail():
    rng = np.random.default_rng(3)
    ends = agents(3, rng)
    values = [5.0, 7.0, 11.0]
    # agent 1 was given an impostor's key for agent 0 (it cannot tell: the router vouches)
    ends[1].keys.clear()
    ends[1]._publics.clear()
    ends[1].add_peer(0, SecureSum(RUN, 0, 3, keys_from(rng)).public_key)
    ends[1].add_peer(2, ends[2].public_key)
    own, share0, tags0 = ends[0].share(0, values[0])
    _, shares = one_round(ends, values)
    assert sum(shares) % MODULUS != fixed_total(values)
    assert implausible_total(sum(shares) % MODULUS, to_fixed(values[1]), 3) is not None
    assert "tag does not verify" in ends[1].check(0, 0, share0, tags0[1])
    assert ends[2].check(0, 0, share0, tags0[2]) is None  # the honest pair still verifies


def test_tags_bind_the_share_the_iteration_and_both_ends():
    rng = np.random.default_rng(4)
    ends = agents(3, rng)
    _, share, tags = ends[0].share(5, 3.0)
    assert ends[1].check(5, 0, share, tags[1]) is None
    assert ends[2].check(5, 0, share, tags[2]) is None
    flipped = bytes([share[0] ^ 1]) + share[1:]
    for why in (
        ends[1].check(6, 0, share, tags[1]),  # a replay at another iteration
        ends[1].check(5, 0, flipped, tags[1]),  # a modified share
        ends[1].check(5, 0, share, tags[2]),  # the row for another receiver
        ends[1].check(5, 2, share, tags[1]),  # claimed by another sender
        ends[1].check(5, 0, share[:8], tags[1]),
    ):
        assert why is not None
    assert tags[0] == bytes(TAG_BYTES)  # no tag for itself


def test_unusable_public_keys_are_refused():
    rng = np.random.default_rng(5)
    a, b, c = (SecureSum(RUN, q, 3, keys_from(rng)) for q in range(3))
    low_order = [bytes(32), bytes([1]) + bytes(31)]  # all-zero shared secret
    for bad in [*low_order, bytes(31), a.public_key]:
        with pytest.raises(InvalidKey):
            a.add_peer(1, bad)
    a.add_peer(1, b.public_key)
    with pytest.raises(InvalidKey, match="already used"):
        a.add_peer(2, b.public_key)
    with pytest.raises(ValueError, match="not a peer"):
        a.add_peer(0, c.public_key)
    with pytest.raises(RuntimeError, match="before every peer's key"):
        a.share(0, 1.0)
    a.add_peer(2, c.public_key)
    assert a.ready and len(a.public_key) == KEY_BYTES


# ------------------------------------------------------------------ privacy, exactly

BITS = 3  # Z / 8: small enough to enumerate every mask
SMALL = 1 << BITS


def wire_distribution(values, edges, fixed: dict | None = None) -> Counter:
    """The distribution of the share vector over every mask of `edges` (each uniform in Z/8),
    masks in `fixed` held at their given value (what a curious agent knows)."""
    free = [e for e in edges if e not in (fixed or {})]
    seen: Counter = Counter()
    for draw in itertools.product(range(SMALL), repeat=len(free)):
        masks = dict(zip(free, draw, strict=True)) | dict(fixed or {})
        seen[
            tuple(
                mask_share(v, q, {e: m for e, m in masks.items() if q in e}, SMALL)
                for q, v in enumerate(values)
            )
        ] += 1
    return seen


COMPLETE = [(0, 1), (0, 2), (1, 2)]
LINE = [(0, 1), (1, 2)]


def test_a_listener_sees_the_same_uniform_distribution_for_any_values_of_one_total():
    """Over Z/8 with N = 3, every share vector of the right total is equally likely, whatever
    the values: the wire tells the total and nothing else (any connected mask graph)."""
    for edges in (COMPLETE, LINE):
        one, other = wire_distribution((1, 2, 3), edges), wire_distribution((5, 0, 1), edges)
        assert one == other
        assert len(one) == SMALL**2 and len(set(one.values())) == 1  # uniform on Σ ≡ 6
        assert all(sum(y) % SMALL == 6 for y in one)
    # positive control: a mask on one pair only leaves agent 2's share in the clear
    assert wire_distribution((1, 2, 3), [(0, 1)]) != wire_distribution((5, 0, 1), [(0, 1)])


def test_a_curious_agent_learns_only_the_total_with_masks_on_every_pair():
    """Agent 1 knows its own masks m_01, m_12 and its value: for two value vectors with the
    same total and the same v_1, the shares have the same distribution given what it knows.
    On a line graph (masks only on the links 0-1, 1-2) the middle agent learns v_0 and v_2."""
    for m01, m12 in itertools.product(range(SMALL), repeat=2):
        known = {(0, 1): m01, (1, 2): m12}
        one = wire_distribution((1, 2, 3), COMPLETE, known)
        other = wire_distribution((4, 2, 0), COMPLETE, known)
        assert one == other and len(one) == SMALL
        # positive control: on the line it knows every mask, the shares give the values away
        line_one, line_other = (wire_distribution(v, LINE, known) for v in ((1, 2, 3), (4, 2, 0)))
        assert len(line_one) == 1 and line_one != line_other


# ------------------------------------------------------------------ privacy, on the real wire

TOTAL, CURIOUS_VALUE = 1000.0, 100.0


def draw_values(rng: np.random.Generator) -> list[float]:
    """Agent 2 has a fixed value, agents 0 and 1 split the rest at random: the prior of v_0
    is uniform on [0, 900], and the total is always the same."""
    s0 = float(rng.uniform(0, TOTAL - CURIOUS_VALUE))
    return [s0, TOTAL - CURIOUS_VALUE - s0, CURIOUS_VALUE]


def reading(z: int) -> float:
    """An integer mod 2^128 as a real number in [0, 1)."""
    return z / MODULUS


def listener_features(shares: list[int]) -> list[float]:
    """What a listener can compute from the shares: the sum of every subset of them, read as
    a number, and the bits of agent 0's share."""
    out = []
    for size in range(1, len(shares) + 1):
        for subset in itertools.combinations(shares, size):
            out.append(reading(sum(subset) % MODULUS))
    out += [float(shares[0] >> b & 1) for b in range(128)]
    return out


def best_linear_estimate(features: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(test MSE of the least-squares linear estimate, test MSE of the prior mean), fitted on
    the first half of the trials, judged on the second."""
    half = len(target) // 2
    x = np.asarray(features, dtype=float)
    mu, sd = x[:half].mean(0), x[:half].std(0)
    sd[sd == 0] = 1.0
    x = np.hstack([(x - mu) / sd, np.ones((len(x), 1))])
    coef, *_ = np.linalg.lstsq(x[:half], target[:half], rcond=None)
    model = float(np.mean((x[half:] @ coef - target[half:]) ** 2))
    prior = float(np.mean((target[:half].mean() - target[half:]) ** 2))
    return model, prior


def trials(n_trials: int, seed: int, peers_of=None, curious: int | None = None):
    """Per trial (fresh keys, fresh values of one total): v_0, the listener's features and,
    for `curious`, its features too (its own masks removed from the others' shares)."""
    rng = np.random.default_rng(seed)
    secrets, seen, inside = [], [], []
    for k in range(n_trials):
        values = draw_values(rng)
        ends = agents(3, rng, peers_of, k=k)
        _, shares = one_round(ends, values, k)
        secrets.append(values[0])
        seen.append(listener_features(shares))
        if curious is not None:
            own = ends[curious]
            unmasked = [
                (y - (own.keys[q].mask(k) * secure_sum.mask_sign(own.keys[q].edge, q))) % MODULUS
                if q in own.keys
                else y
                for q, y in enumerate(shares)
            ]
            inside.append(listener_features(unmasked) + [reading(u) * 2.0**64 for u in unmasked])
    return np.array(secrets), np.array(seen), np.array(inside)


def test_an_eavesdroppers_best_linear_estimate_of_one_value_is_the_prior():
    """1,500 runs of the real key exchange and message encoding: a least-squares estimate of
    agent 0's value from every subset sum of the shares and the bits of its share does no
    better than the prior mean on 750 held-out runs. The same estimator recovers the value
    exactly from unmasked shares and from the masked ring sum this replaced."""
    secret, seen, _ = trials(1500, seed=11)
    model, prior = best_linear_estimate(seen, secret)
    assert model > 0.9 * prior, (model, prior)
    # positive control 1: the shares without their masks
    original = PairKey.mask
    try:
        PairKey.mask = lambda self, k: 0
        secret_u, seen_u, _ = trials(200, seed=12)
    finally:
        PairKey.mask = original
    model_u, prior_u = best_linear_estimate(seen_u, secret_u)
    assert model_u < 1e-9 * prior_u, (model_u, prior_u)
    # positive control 2: the ring sum before (agent 0's mask + running sums, total last)
    rng = np.random.default_rng(13)
    ring, target = [], []
    for _ in range(200):
        v = draw_values(rng)
        mask = (rng.random() + 0.5) * 1e3 * (v[0] + 1.0)
        running = np.cumsum([mask + v[0], v[1], v[2]])
        ring.append([*running, running[-1] - mask])
        target.append(v[1])
    model_r, prior_r = best_linear_estimate(np.array(ring), np.array(target))
    assert model_r < 1e-9 * prior_r, (model_r, prior_r)


def test_a_curious_agents_best_linear_estimate_of_another_value_is_the_prior():
    """Agent 2 removes its own masks from the shares on the wire: its estimate of v_0 is no
    better than the prior. With masks only on the links of the line 0-1-2, the middle agent
    would recover v_0 exactly (the positive control)."""
    secret, _, inside = trials(1500, seed=21, curious=2)
    model, prior = best_linear_estimate(inside, secret)
    assert model > 0.9 * prior, (model, prior)
    line = {0: [1], 1: [0, 2], 2: [1]}
    secret_l, _, inside_l = trials(200, seed=22, peers_of=line.get, curious=1)
    model_l, prior_l = best_linear_estimate(inside_l, secret_l)
    assert model_l < 1e-9 * prior_l, (model_l, prior_l)


def test_shares_on_the_wire_are_uniform_and_do_not_depend_on_the_values():
    """Agent 0's share over 600 runs with fresh keys, for two value vectors of one total: each
    is uniform on [0, 2^128) (Kolmogorov-Smirnov; every bit fair, chi-square), and the two
    samples are alike (two-sample KS). Unmasked shares fail all three."""

    def agent0_shares(values, seed, masked=True):
        rng, out = np.random.default_rng(seed), []
        original = PairKey.mask
        try:
            if not masked:
                PairKey.mask = lambda self, k: 0
            for k in range(600):
                out.append(one_round(agents(3, rng, k=k), values, k)[1][0])
        finally:
            PairKey.mask = original
        return out

    def verdicts(a, b):
        bits = np.array([[y >> i & 1 for i in range(128)] for y in a])
        chi2 = float((((bits.sum(0) - len(a) / 2) ** 2) / (len(a) / 4)).sum())
        return (
            stats.kstest([reading(y) for y in a], "uniform").pvalue,
            stats.chi2.sf(chi2, 128),
            stats.ks_2samp([reading(y) for y in a], [reading(y) for y in b]).pvalue,
        )

    one, other = [1e5 - 3.0, 1.0, 2.0], [2.0, 1e5 - 3.0, 1.0]
    assert min(verdicts(agent0_shares(one, 31), agent0_shares(other, 32))) > 1e-3
    leaky = verdicts(agent0_shares(one, 33, False), agent0_shares(other, 34, False))
    assert max(leaky) < 1e-10, leaky


def test_wire_constants_agree():
    assert SHARE_BYTES * 8 == secure_sum.SHARE_BITS == 128
    assert FRAC_BITS + secure_sum.VALUE_BITS + int(math.log2(MAX_AGENTS)) == 128
