"""Each fast path of the ADMM update leaves the result unchanged within tolerance: the
end-of-ADMM consensus residual and every agent's KL, on a real (small) navigation rollout."""

from __future__ import annotations

import dataclasses
import statistics

import pytest
import torch

from agent_node import inprocess
from agent_node.steps import make_learners
from env_server import BatchedEnv
from run_contract.config import RunConfig
from run_contract.hyperparameters import PAPER_STEP, NetworkConfig, UpdateConfig
from topology import build, incident_edges, schedule

from .conftest import default_dtype


@pytest.fixture(autouse=True)
def _float32():
    with default_dtype(torch.float32):
        yield


def prepared(n_agents: int):
    cfg = RunConfig(
        n_agents=n_agents, episodes=8, steps=25, seed=5, network=NetworkConfig(hidden=(32, 32))
    )
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    agents = make_learners(cfg)
    inprocess.rollout(cfg, env, agents, 0)
    inprocess.scale_advantages(cfg, agents)
    return cfg, agents


def run(agents, upd: UpdateConfig, kind: str, rounds: int):
    graph = build("ring", len(agents))
    learners = {a.q: a.learner(incident_edges(graph, a.q), upd) for a in agents}
    stats = inprocess.run_admm(learners, schedule(graph, kind, rounds))
    last = {}
    for round_stats in stats:
        for s in round_stats:
            last[s.edge] = s.residual
    residual = statistics.mean(last.values())
    kls = [lr.kl(lr.theta) for lr in learners.values()]
    return residual, kls, learners


# the paper's step (Fisher closed form, network heads, guard): the fast paths it has
BASE = dataclasses.replace(UpdateConfig(max_kl=0.003, beta=1.0), **PAPER_STEP)


@pytest.mark.parametrize(
    "slow",
    [
        {"warm_start": False},
        {"fisher_stride": 1},
        {"cg_tol": 1e-10},
        {"closed_form_jacobians": False},
    ],
    ids=lambda d: next(iter(d)),
)
def test_fast_path_leaves_residual_and_kl_unchanged(slow):
    _, agents = prepared(3)
    fast_res, fast_kl, _ = run(agents, BASE, "cyclic", 30)
    slow_res, slow_kl, _ = run(agents, dataclasses.replace(BASE, **slow), "cyclic", 30)
    assert fast_res == pytest.approx(slow_res, abs=0.07), (fast_res, slow_res)
    for fast, slow_k in zip(fast_kl, slow_kl, strict=True):
        assert fast <= BASE.guard_kl_factor * BASE.max_kl
        assert fast == pytest.approx(slow_k, rel=0.1), (fast_kl, slow_kl)


def test_krylov_recycling_leaves_residual_and_kl_unchanged_with_fewer_fisher_products():
    _, agents = prepared(3)
    graph = build("ring", 3)
    out = {}
    for name, upd in {"warm": BASE, "recycled": dataclasses.replace(BASE, cg_recycle=40)}.items():
        learners = {a.q: a.learner(incident_edges(graph, a.q), upd) for a in agents}
        calls = [0]
        for lr in learners.values():  # count every Fisher product, the warm starts' included

            def counted(v, fvp=lr._fvp, calls=calls):
                calls[0] += 1
                return fvp(v)

            lr._fvp = counted
        stats = inprocess.run_admm(learners, schedule(graph, "cyclic", 30))
        last = {s.edge: s.residual for r in stats for s in r}
        kls = [lr.kl(lr.theta) for lr in learners.values()]
        out[name] = (statistics.mean(last.values()), kls, calls[0])
    (w_res, w_kl, w_calls), (r_res, r_kl, r_calls) = out["warm"], out["recycled"]
    assert r_res == pytest.approx(w_res, abs=0.07), (r_res, w_res)
    for r, w in zip(r_kl, w_kl, strict=True):
        assert r <= BASE.guard_kl_factor * BASE.max_kl
        assert r == pytest.approx(w, rel=0.1), (r_kl, w_kl)
    assert r_calls < w_calls, (r_calls, w_calls)


@pytest.mark.parametrize(
    "upd", [BASE, UpdateConfig(max_kl=0.003, beta=1.0)], ids=["paper_step", "default"]
)
def test_closed_form_jacobians_give_the_same_parameters(upd):
    """ScoreJacobian's closed form against torch.func through the module (AutogradJacobian),
    for the paper's step and for the default sample-space Gauss-Newton solve."""
    _, agents = prepared(3)
    _, _, fast = run(agents, upd, "cyclic", 9)
    _, _, slow = run(agents, dataclasses.replace(upd, closed_form_jacobians=False), "cyclic", 9)
    for q in fast:
        assert not torch.equal(fast[q].theta, fast[q].theta_old), q  # it moved
        assert torch.allclose(fast[q].theta, slow[q].theta, atol=1e-4), q


def test_matching_schedule_works_disjoint_links_together_with_the_same_result():
    """N = 4 ring: matching rounds hold two disjoint links; cyclic runs them one by one."""
    _, agents = prepared(4)
    graph = build("ring", 4)
    rounds = schedule(graph, "matching", 20)
    assert all(len(r) == 2 for r in rounds)
    match_res, match_kl, _ = run(agents, BASE, "matching", 20)
    cyc_res, cyc_kl, _ = run(agents, BASE, "cyclic", 40)  # the same activations per link
    assert match_res == pytest.approx(cyc_res, abs=0.07)
    for a, b in zip(match_kl, cyc_kl, strict=True):
        assert a == pytest.approx(b, rel=0.15)  # same activations per link, other order
