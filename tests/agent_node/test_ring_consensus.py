"""Three tiny agents on a ring, in one process: ADMM reaches consensus inside the trust regions."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from agent_node.learner import MatrpoLearner, run_admm
from agent_node.log_ratio import log_ratios
from agent_node.policy import FactoredPolicy, flat_params
from run_contract.hyperparameters import UpdateConfig
from topology import incident_edges, ring, schedule

N, A, M, STATE = 3, 5, 16, 4
# Over-parameterised like real policies (D = 655 > N·M = 48), so that the agents' log-ratio
# spaces overlap and consensus is reachable; β is large against the unit-scale advantages
# (ADMM is invariant to scaling Â, β and y together).
HIDDEN, BETA = (32,), 10.0
# N network heads (the paper's local policy) with the Gauss-Newton step, where the closed form
# is exact; every activation used. (The paper's Fisher closed form with the guard does not
# converge here once the guard no longer holds θ still: its gain on the disagreement exceeds 2.)
# the default's copies of the non-acting heads, with the tiny problem's exact CG
COPIES = UpdateConfig(
    max_kl=0.003,
    beta=BETA,
    primal_cg_iters=20,
    cg_damping=1e-3,
    fisher_stride=1,
    primal="gauss_newton",
    other_heads="copies",
    guard=False,
    final_line_search=True,
    cg_recycle=0,
)
NETWORK_HEADS = UpdateConfig(
    max_kl=0.003,
    beta=BETA,
    primal_cg_iters=20,
    primal="gauss_newton",
    other_heads="network",
    guard=False,
    final_line_search=True,
    cg_recycle=0,
    admm_tol=0.0,
    admm_patience=0,
)


def ring_of_learners(cfg: UpdateConfig, seed: int = 0) -> dict[int, MatrpoLearner]:
    """Aligned samples: one joint action and one world state per sample; each agent sees its
    own (linearly mixed) view of the state, has its own network and its own advantages."""
    gen = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, A, (M, N), generator=gen)
    state = torch.randn(M, STATE, generator=gen)
    graph = ring(N)
    learners = {}
    for q in range(N):
        torch.manual_seed(seed + 10 + q)
        policy = FactoredPolicy(STATE, N, A, hidden=HIDDEN).double()
        obs = state @ torch.randn(STATE, STATE, generator=gen)
        adv = torch.randn(M, generator=gen)
        learners[q] = MatrpoLearner(
            q, policy, flat_params(policy), obs, actions, adv, incident_edges(graph, q), cfg
        )
    return learners


@pytest.mark.parametrize("kind", ["cyclic", "matching"])
def test_ring_reaches_consensus_within_trust_region(kind):
    cfg = NETWORK_HEADS
    learners = ring_of_learners(cfg)
    rounds = schedule(ring(N), kind, 90)
    stats = run_admm(learners, rounds)
    per_edge: dict = {}
    for round_stats in stats:
        for s in round_stats:
            per_edge.setdefault(s.edge, []).append(s.residual)
    for edge, residuals in per_edge.items():
        assert residuals[-1] < 0.1 * residuals[0], (edge, residuals[0], residuals[-1])
    for q, learner in learners.items():
        theta = learner.finalize()
        assert learner.kl(theta) <= cfg.max_kl, q
        assert not torch.equal(theta, learner.theta_old), q


def test_consensus_means_the_heads_agree():
    """After ADMM every agent's head-n log-ratio is close to every other agent's."""
    cfg = NETWORK_HEADS
    learners = ring_of_learners(cfg, seed=1)
    run_admm(learners, schedule(ring(N), "cyclic", 90))
    ratios = [
        log_ratios(lr.policy, lr.theta, lr.obs, lr.actions, lr.logp_old) for lr in learners.values()
    ]
    spread = max(float((ratios[i] - ratios[j]).norm()) for i in range(N) for j in range(N))
    size = max(float(r.norm()) for r in ratios)
    # independent steps would leave a spread of order the size itself (≈ 1.4×)
    assert size > 0 and spread < 0.3 * size, (spread, size)


def residuals_by_edge(stats):
    per_edge: dict = {}
    for round_stats in stats:
        for s in round_stats:
            per_edge.setdefault(s.edge, []).append(s.residual)
    return per_edge


@pytest.mark.parametrize("primal", ["gauss_newton", "exact"])
def test_copies_with_jacobi_reach_consensus_and_keep_the_acting_head_in_its_region(primal):
    """(With primal='fisher' the closed form's H̄ ≠ G and the same run ends at 0.80.)"""
    # every round (no stopping), for the residual curve
    cfg = dataclasses.replace(COPIES, primal=primal, admm_tol=0.0, admm_patience=0)
    learners = ring_of_learners(cfg)
    stats = run_admm(learners, schedule(ring(N), "jacobi", 30))
    for edge, residuals in residuals_by_edge(stats).items():
        # both ends report the same residual, every round
        assert residuals[0::2] == residuals[1::2], edge
        assert len(residuals) == 60 and residuals[-1] < 0.05, (edge, residuals[-1])
    for q, learner in learners.items():
        assert learner.primal_steps == 30  # one per round: no agent idles
        theta = learner.finalize()
        assert learner.kl(theta) <= cfg.max_kl, q
        assert not torch.equal(theta, learner.theta_old), q


def test_links_stop_together_when_converged():
    cfg = dataclasses.replace(COPIES, admm_tol=0.2, admm_patience=5)
    learners = ring_of_learners(cfg, seed=2)
    stats = run_admm(learners, schedule(ring(N), "jacobi", 60))
    per_edge = residuals_by_edge(stats)
    for edge, residuals in per_edge.items():
        ends = [learners[q] for q in edge]
        assert not any(end.active(edge) for end in ends), edge  # stopped at both ends
        last = residuals[-1]
        assert last <= cfg.admm_tol or min(residuals[:-10]) <= min(residuals[-10:]), edge
        assert len(residuals) < 2 * 60, edge  # stopped before the cap
    assert sum(len(r) for r in stats[-1:]) == 0  # the last round had nothing left to do
