"""Plausibility checks on what crosses the wire (docs/security.md, "Plausibility checks"):
honest link messages of real ADMM activations stay well inside `link_ratio_bound`, lies
outside it are dropped by the agent process, which waits on for the genuine message."""

from __future__ import annotations

import dataclasses
from collections import defaultdict, deque

import numpy as np
import pytest
import torch

from agent_node import inprocess
from agent_node.admm import (
    LINK_SAFETY,
    UNGUARDED_KL_FACTOR,
    copies_ratio_bound,
    implausible_link_ratios,
    link_ratio_bound,
)
from agent_node.learner import MatrpoLearner, run_admm
from agent_node.log_ratio import log_ratios
from agent_node.process import AgentProcess, PeerFailure
from agent_node.secure_sum import MODULUS, SecureSum, to_fixed
from agent_node.steps import make_learners, pooled_scale
from bus import KxMsg, LinkMsg, ScaleMsg, all_error_keys, decode, kx_key, link_key, scale_key
from env_server import BatchedEnv
from run_contract.config import RunConfig
from run_contract.hyperparameters import PAPER_STEP, NetworkConfig, UpdateConfig
from topology import build, incidence_sign, incident_edges, schedule

from .conftest import default_dtype
from .test_fast_paths import prepared


@pytest.fixture(autouse=True)
def _float32():
    with default_dtype(torch.float32):
        yield


def mean_square(r: torch.Tensor) -> float:
    return float((r.double() ** 2).sum()) / r.shape[1]


def test_bound_is_the_safety_factor_times_twice_the_kl_cap():
    upd = UpdateConfig(max_kl=0.003, **PAPER_STEP)  # the guard on
    assert link_ratio_bound(upd) == pytest.approx(LINK_SAFETY * 2 * 1.5 * 0.003)
    off = dataclasses.replace(upd, guard=False)
    assert link_ratio_bound(off) == pytest.approx(LINK_SAFETY * 2 * UNGUARDED_KL_FACTOR * 0.003)
    assert implausible_link_ratios(np.zeros((3, 10), np.float32), 0.1) is None
    huge = np.full((3, 10), 1e30, np.float32)  # its float32 square overflows: still rejected
    assert "exceeds" in implausible_link_ratios(huge, 0.1)
    # the bound caps every entry at sqrt(M · bound)
    one = np.zeros((3, 100), np.float32)
    one[1, 7] = np.sqrt(100 * 0.1) * 1.01
    assert implausible_link_ratios(one, 0.1) is not None
    one[1, 7] = np.sqrt(100 * 0.1) * 0.99
    assert implausible_link_ratios(one, 0.1) is None


def honest_activations(agents, upd: UpdateConfig, rounds: int):
    """Every activation's (learner, edge, r) of a cyclic ADMM run on the agents' samples."""
    graph = build("ring", len(agents))
    learners = {a.q: a.learner(incident_edges(graph, a.q), upd) for a in agents}
    seen = []
    for edges in schedule(graph, "cyclic", rounds):
        for i, j in edges:
            r_i, r_j = learners[i].activate((i, j)), learners[j].activate((i, j))
            seen += [(learners[i], (i, j), r_i), (learners[j], (i, j), r_j)]
            learners[i].complete((i, j), r_j)
            learners[j].complete((i, j), r_i)
    return seen


def stretched(learner: MatrpoLearner, edge, factor: float) -> torch.Tensor:
    """The signed exact log-ratios of the learner's step made `factor` times as long."""
    theta = learner.theta_old + factor * (learner.theta - learner.theta_old)
    with torch.no_grad():
        lr = log_ratios(learner.policy, theta, learner.obs, learner.actions, learner.logp_old)
    return incidence_sign(edge, learner.agent) * lr


@pytest.mark.parametrize(
    "change",
    [{}, {"link_values": "linear"}, {"guard": False}, {"guard": False, "link_values": "linear"}],
    ids=["guarded", "linear", "unguarded", "unguarded-linear"],
)
def test_honest_link_messages_stay_well_inside_the_bound_and_lies_do_not(change):
    _, agents = prepared(3)
    upd = dataclasses.replace(UpdateConfig(max_kl=0.003, beta=1.0, **PAPER_STEP), **change)
    bound = link_ratio_bound(upd)
    seen = honest_activations(agents, upd, 30)
    # measured, the largest Σr²/M over the bound: 0.032 default, 0.031 linear, 0.0012 unguarded
    # (either); 0.065 in a 40-iteration training of M = 2,000 (docs/security.md)
    assert max(mean_square(r) / bound for _, _, r in seen) < 0.1
    moved = [(lr, e, r) for lr, e, r in seen if mean_square(r) > 0.5 * 2 * upd.max_kl]
    assert len(moved) > len(seen) // 2  # most steps reach the trust region's boundary
    for learner, edge, r in moved:
        assert implausible_link_ratios(torch.full_like(r, 1e30), bound) is not None
        assert implausible_link_ratios(100 * r, bound) is not None
        assert implausible_link_ratios(stretched(learner, edge, 100.0), bound) is not None


@pytest.mark.parametrize("beta", [1.0, 3.0])
def test_honest_copies_stay_inside_their_bound_and_lies_do_not(beta):
    _, agents = prepared(3)
    upd = UpdateConfig(
        max_kl=0.003, beta=beta, other_heads="copies", guard=False, final_line_search=True
    )
    bound, copies_bound = link_ratio_bound(upd), copies_ratio_bound(upd, 3)
    graph = build("ring", 3)
    learners = {a.q: a.learner(incident_edges(graph, a.q), upd) for a in agents}
    seen = []
    for _ in range(20):  # jacobi rounds: every link, every round
        sent = {q: lr.step(incident_edges(graph, q)) for q, lr in learners.items()}
        for i, j in graph.edges:
            seen += [(i, sent[i][(i, j)]), (j, sent[j][(i, j)])]
            learners[i].complete((i, j), sent[j][(i, j)])
            learners[j].complete((i, j), sent[i][(i, j)])
    worst_own = max(mean_square(r[q : q + 1]) for q, r in seen) / bound
    worst_copies = max(mean_square(torch.cat([r[:q], r[q + 1 :]])) for q, r in seen) / copies_bound
    assert worst_own < 0.1 and worst_copies < 0.1, (worst_own, worst_copies)
    for q, r in seen:
        assert implausible_link_ratios(r, bound, (q, copies_bound)) is None
        inflated = r.clone()
        inflated[(q + 1) % 3] *= 1e3  # a copy row the size no honest step has
        assert "(copies)" in implausible_link_ratios(inflated, bound, (q, copies_bound))
        own = r.clone()
        own[q] = 1e3
        assert "(own head)" in implausible_link_ratios(own, bound, (q, copies_bound))


# ------------------------------------------------------------------ the agent process


class FakeBus:
    """In-memory stand-in for `bus.Bus`: per-key queues; `put` may answer (``on_put``)."""

    def __init__(self) -> None:
        self.queues: dict[str, deque] = defaultdict(deque)
        self.puts: list[tuple[str, bytes]] = []
        self.on_put = None

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, payload))
        if self.on_put is not None:
            self.on_put(key, payload)

    def recv(self, key: str, timeout: float = 0):
        queue = self.queues[key]
        return queue.popleft() if queue else None

    def messages(self, key, timeout, *, check, timed_out, poll_s):
        while True:  # bounded: every pass pops a message or raises
            check()
            if not self.queues[key]:
                raise timed_out()
            yield self.queues[key].popleft()

    def send(self, key: str, msg) -> None:
        self.queues[key].append((key, msg.encode()))


def two_agents(cfg: RunConfig):
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    agents = make_learners(cfg)
    inprocess.rollout(cfg, env, agents, 0)
    inprocess.scale_advantages(cfg, agents)
    return agents


def process(cfg: RunConfig, tmp_path, q: int, bus: FakeBus) -> AgentProcess:
    proc = AgentProcess(cfg, tmp_path, bus, q)
    proc._ctl_error = all_error_keys(cfg.run_id)
    return proc


CFG2 = RunConfig(
    n_agents=2, episodes=4, steps=10, seed=5, link_timeout_s=1.0,
    network=NetworkConfig(hidden=(16, 16)), schedule="cyclic",
    update=UpdateConfig(admm_activations=6, **PAPER_STEP),
)  # fmt: skip  # the lies below are the same for any step: the paper's, every activation used


def test_lying_neighbour_is_dropped_and_the_genuine_messages_give_the_same_result(tmp_path):
    """Before every genuine message of agent 1, it also sends r = 1e30, 100·r, a copy of its r
    for the next activation (from the future) and one for the last (stale): agent 0 drops
    them all, counted, and ends with exactly the parameters of the honest exchange."""
    cfg, edge, k = CFG2, (0, 1), 0
    ref = two_agents(cfg)
    rounds = schedule(build("ring", 2), cfg.schedule, cfg.update.admm_activations, cfg.seed, k)
    learners = {a.q: a.learner(incident_edges(build("ring", 2), a.q)) for a in ref}
    run_admm(learners, rounds)

    agents, bus = two_agents(cfg), FakeBus()
    neighbour = agents[1].learner([edge])
    proc = process(cfg, tmp_path, 0, bus)
    proc.agent = agents[0]
    back = link_key(cfg.run_id, 0, 1, 1)

    def answer(key: str, payload: bytes) -> None:
        mine = decode(payload, LinkMsg)
        r = neighbour.activate(edge)
        neighbour.complete(edge, torch.from_numpy(mine.r))
        a, genuine = mine.activation, r.numpy()
        for lie in (
            LinkMsg(k, a, 1, edge, np.full_like(genuine, 1e30)),
            LinkMsg(k, a, 1, edge, 100 * genuine),
            LinkMsg(k, a + 1, 1, edge, genuine),  # from the future: never used later either
            LinkMsg(k, max(a - 1, 0) if a else a + 2, 1, edge, genuine),
        ):
            bus.send(back, lie)
        bus.send(back, LinkMsg(k, a, 1, edge, genuine))

    bus.on_put = answer
    proc.admm(k)
    assert torch.equal(agents[0].theta, learners[0].theta)
    assert not torch.equal(agents[0].theta, ref[0].theta)  # it moved
    n = cfg.update.admm_activations
    assert proc.drops.counts == {"value": 2 * n, "stale": 2 * n}
    assert proc.drops.by_key[("value", back)] == 2 * n


def test_a_neighbour_that_only_lies_ends_in_a_timeout_naming_it(tmp_path):
    cfg, edge = CFG2, (0, 1)
    agents, bus = two_agents(cfg), FakeBus()
    proc = process(cfg, tmp_path, 0, bus)
    proc.agent = agents[0]
    back = link_key(cfg.run_id, 0, 1, 1)
    m = cfg.samples

    def lies(key, payload):
        for _ in range(3):
            bus.send(back, LinkMsg(0, 0, 1, edge, np.full((2, m), 50.0, np.float32)))

    bus.on_put = lies
    with pytest.raises(PeerFailure) as err:
        proc.admm(0)
    text = str(err.value)
    assert "no link (0, 1) message of activation 0 (iteration 0) from agent_1" in text
    assert "(timeout; agent_1 still alive); dropped on" in text and "3 value" in text


def octets(data: bytes) -> np.ndarray:
    return np.frombuffer(data, dtype=np.uint8).copy()


def share_msg(k: int, end: SecureSum, share: bytes, tags: list[bytes]) -> ScaleMsg:
    return ScaleMsg(k, end.q, octets(share), octets(b"".join(tags)).reshape(end.n, 16))


def play_the_others(cfg: RunConfig, bus: FakeBus, me: int, values: dict[int, float], lie=None):
    """Answer agent `me`'s public key and share over `bus` as the other agents (real ends of
    the secure sum), each genuine message after forged and out-of-place ones. `lie(k, q, y)`
    may replace agent q's share y (an int), which it then authenticates as its own."""
    run, n = cfg.run_id, cfg.agents
    ends = {q: SecureSum(run, q, n) for q in values}
    for a in ends.values():
        for b in ends.values():
            if a is not b:
                a.add_peer(b.q, b.public_key)

    def answer(key: str, payload: bytes) -> None:
        if key == kx_key(run, me):
            mine = decode(payload, KxMsg)
            for q, end in ends.items():
                end.add_peer(me, mine.public_key.tobytes())
                back = kx_key(run, q)
                bus.send(back, KxMsg(mine.iteration, q, octets(bytes(32))))  # low order: value
                bus.send(back, KxMsg(mine.iteration + 1, q, octets(end.public_key)))  # stale
                bus.send(back, KxMsg(mine.iteration, q, octets(end.public_key)))
        elif key == scale_key(run, me):
            k = decode(payload, ScaleMsg).iteration
            for q, end in ends.items():
                _, share, tags = end.share(k, values[q])
                back = scale_key(run, q)
                bus.send(back, share_msg(k, end, bytes(16), tags))  # forged: its tag fails
                _, later, later_tags = end.share(k + 1, values[q])
                bus.send(back, share_msg(k, end, later, later_tags))  # a replay: tag fails
                bus.send(back, share_msg(k + 1, end, later, later_tags))  # stale
                if lie is not None:
                    y = lie(k, q, int.from_bytes(share, "little")).to_bytes(16, "little")
                    tags = [end.keys[p].tag(k, q, p, y) if p in end.keys else t
                            for p, t in enumerate(tags)]  # fmt: skip
                    share = y
                bus.send(back, share_msg(k, end, share, tags))

    bus.on_put = answer
    return ends


SCALE_CFG = RunConfig(n_agents=3, episodes=4, steps=10, link_timeout_s=1.0)


@pytest.mark.parametrize("me", [0, 1, 2])
def test_the_secure_sum_drops_forged_keys_and_shares_and_equals_the_reference(tmp_path, me):
    """Agent `me`'s process over an in-memory bus, the others played by the test: a low-order
    public key, a share with a bad tag and a replayed share of another iteration are `value`
    drops, other iterations `stale`; the scale is the in-process reference's bit for bit, in
    two iterations with one key exchange; its share is uniformly random bytes, not its value."""
    cfg, bus = SCALE_CFG, FakeBus()
    values = {0: 7.5, 1: 1234.0625, 2: 0.1}
    own = values.pop(me)
    play_the_others(cfg, bus, me, values)
    proc = process(cfg, tmp_path, me, bus)
    for k in (0, 1):
        expected = pooled_scale([own if q == me else values[q] for q in range(3)], cfg.samples)
        assert proc.scale(k, own) == expected
    puts = [key for key, _ in bus.puts]
    assert puts == [kx_key(cfg.run_id, me), scale_key(cfg.run_id, me), scale_key(cfg.run_id, me)]
    assert proc.drops.counts == {"value": 2 + 2 * 2 * 2, "stale": 2 + 2 * 2}
    for q in values:
        assert proc.drops.by_key[("value", scale_key(cfg.run_id, q))] == 2 * 2
        assert proc.drops.by_key[("value", kx_key(cfg.run_id, q))] == 1
    sent = decode(bus.puts[1][1], ScaleMsg)
    assert int.from_bytes(sent.share.tobytes(), "little") != to_fixed(own)


def test_a_share_that_its_masks_do_not_explain_stops_the_agent_and_inflation_is_not_seen(tmp_path):
    """An authorised agent that lies about its own share (authenticated, so not droppable):
    a total below the receiver's own value ends in a PeerFailure naming the secure sum; an
    inflated total cannot be told from the truth and only shrinks the scale."""
    cfg, own = SCALE_CFG, 50.0
    values = {0: 7.5, 2: 3.0}
    bus = FakeBus()
    play_the_others(cfg, bus, 1, values, lie=lambda k, q, y: (y - to_fixed(100.0)) % MODULUS)
    with pytest.raises(PeerFailure, match="implausible secure sum of iteration 0: total .* below"):
        process(cfg, tmp_path, 1, bus).scale(0, own)
    bus = FakeBus()
    play_the_others(cfg, bus, 1, values,
                    lie=lambda k, q, y: (y + to_fixed(40.0) * (q == 0)) % MODULUS)  # fmt: skip
    inflated = process(cfg, tmp_path, 1, bus).scale(0, own)
    assert inflated == pooled_scale([7.5 + 40.0, own, 3.0], cfg.samples)


def test_an_agent_that_never_sends_its_public_key_ends_in_a_timeout_naming_it(tmp_path):
    cfg, bus = SCALE_CFG, FakeBus()
    proc = process(cfg, tmp_path, 1, bus)
    bus.send(kx_key(cfg.run_id, 0), KxMsg(0, 0, octets(bytes([1]) + bytes(31))))  # low order
    with pytest.raises(PeerFailure) as err:
        proc.scale(0, 1.0)
    text = str(err.value)
    assert "no secure-sum public key (iteration 0) from agent_0 within 1 s" in text
    assert "1 value" in text
