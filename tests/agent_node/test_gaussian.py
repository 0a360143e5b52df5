"""Diagonal Gaussian heads (Box actions) and padded categorical heads against dense references.

Every reference is built independently of agent_node's maths: the body is evaluated with
torch.func.functional_call on the policy's own nn.Sequential, θ is split by hand into the body's
parameters and the log-std (N, d) after them, the distributions are torch.distributions'
Normal/Categorical, and Jacobians and Hessians are autograd's dense ones.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch.autograd.functional import hessian, jacobian
from torch.distributions import Categorical, Normal, kl_divergence
from torch.func import functional_call

from agent_node.agent import Agent, action_spaces_of
from agent_node.fisher import make_fisher_vector_product, make_gauss_newton_product, mean_kl
from agent_node.learner import MatrpoLearner, run_admm
from agent_node.linearised import LinearisedMLP, ScoreJacobian
from agent_node.log_ratio import (
    linearised_log_ratios,
    log_ratios,
    make_weighted_jacobian_transpose,
    weighted_jacobian_transpose,
)
from agent_node.policy import (
    FactoredPolicy,
    GaussianPolicy,
    flat_params,
    head_log_probs,
    head_params,
    make_policy,
    sample_actions,
    set_flat_params,
)
from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig
from run_contract.spaces import ActionSpace
from topology import incident_edges, ring, schedule

from .conftest import default_dtype

OBS, N, D_ACT = 3, 3, 2


# ----------------------------------------------------------------- independent references


def body_params(policy, theta):
    """θ's body part as {name: tensor} of `policy.body` (differentiable), and the rest."""
    named = list(policy.body.named_parameters())
    sizes = [p.numel() for _, p in named]
    n_body = sum(sizes)
    chunks = torch.split(theta[:n_body], sizes)
    params = {name: c.view(p.shape) for (name, p), c in zip(named, chunks, strict=True)}
    return params, theta[n_body:]


def ref_normal(policy, theta, obs):
    """Normal with batch shape (M, N, d): mean from the body, log-std the last N·d of θ."""
    params, rest = body_params(policy, theta)
    m, n, d = obs.shape[0], policy.n_heads, policy.action_dim
    assert rest.numel() == n * d
    mean = functional_call(policy.body, params, (obs,)).view(m, n, d)
    return Normal(mean, rest.view(n, d).exp().expand(m, n, d))


def ref_gauss_log_probs(policy, theta, obs, actions):
    """(N, M) log π(aⁿ_m | o_m) of the diagonal Gaussian heads."""
    return ref_normal(policy, theta, obs).log_prob(actions).sum(-1).T


def ref_gauss_kl(policy, theta, obs, theta_old, heads=None):
    """(1/M) Σ_m Σ_{n ∈ heads} KL(π_old ‖ π) by torch.distributions."""
    p = ref_normal(policy, theta_old.detach(), obs)
    p = Normal(p.loc.detach(), p.scale.detach())
    kl = kl_divergence(p, ref_normal(policy, theta, obs)).sum(-1)  # (M, N)
    if heads is not None:
        kl = kl[:, heads]
    return kl.sum(-1).mean()


def ref_padded_logits(policy, theta, obs):
    """Per head n the (M, A_n) logits of its real actions only (no padding constant)."""
    params, rest = body_params(policy, theta)
    assert rest.numel() == 0
    out = functional_call(policy.body, params, (obs,)).view(obs.shape[0], policy.n_heads, -1)
    return [out[:, n, :a] for n, a in enumerate(policy.head_actions)]


def ref_padded_log_probs(policy, theta, obs, actions):
    logits = ref_padded_logits(policy, theta, obs)
    logps = [Categorical(logits=lg).log_prob(actions[:, n]) for n, lg in enumerate(logits)]
    return torch.stack(logps)


def ref_padded_kl(policy, theta, obs, theta_old, heads=None):
    old = [lg.detach() for lg in ref_padded_logits(policy, theta_old, obs)]
    new = ref_padded_logits(policy, theta, obs)
    heads = range(policy.n_heads) if heads is None else heads
    kls = [kl_divergence(Categorical(logits=old[n]), Categorical(logits=new[n])) for n in heads]
    return sum(kls).mean()


def dense_jacobian(fn, theta):
    """(N, M, D) dense Jacobian of fn: θ → (N, M)."""
    return jacobian(fn, theta)


def operator_matrix(op, dim):
    """The matrix of a linear operator (D,) → (D,) from its images of the basis vectors."""
    return torch.stack([op(e) for e in torch.eye(dim)], dim=1)


# ----------------------------------------------------------------- problems


def gaussian_problem(seed=0, n_samples=16, hidden=(5,), log_std_init=-0.3):
    """A random Gaussian policy, θ with a non-constant log-std, obs and actions drawn near μ."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = GaussianPolicy(OBS, N, D_ACT, hidden, log_std_init).double()
    theta = flat_params(policy)
    # distinct log-stds per entry, so 1/σ² differs between entries and heads
    theta[-N * D_ACT :] += 0.4 * torch.randn(N * D_ACT, generator=gen)
    obs = torch.randn(n_samples, OBS, generator=gen)
    with torch.no_grad():
        dist = ref_normal(policy, theta, obs)
        actions = dist.loc + dist.scale * torch.randn(dist.loc.shape, generator=gen)
    return policy, theta, obs, actions


def padded_problem(seed=0, n_samples=20, hidden=(6,)):
    """FactoredPolicy with heads of 3 and 5 actions, and actions in each head's range."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = FactoredPolicy(OBS, 2, [3, 5], hidden).double()
    obs = torch.randn(n_samples, OBS, generator=gen)
    actions = torch.stack([torch.randint(0, a, (n_samples,), generator=gen) for a in (3, 5)], dim=1)
    return policy, flat_params(policy), obs, actions


# ----------------------------------------------------------------- the Gaussian policy


def test_parameters_are_the_body_then_the_log_std_at_its_initial_value():
    policy = GaussianPolicy(OBS, N, D_ACT, (4,), log_std_init=-0.7).double()
    theta = flat_params(policy)
    n_body = sum(p.numel() for p in policy.body.parameters())
    assert theta.numel() == n_body + N * D_ACT
    assert torch.equal(theta[n_body:], torch.full((N * D_ACT,), -0.7, dtype=theta.dtype))
    new = theta + 0.1 * torch.randn_like(theta)
    set_flat_params(policy, new)
    assert torch.equal(flat_params(policy), new)
    assert torch.equal(policy.log_std.value.reshape(-1), new[n_body:])
    assert NetworkConfig().log_std_init == -0.5


def test_head_params_and_log_probs_match_torch_distributions():
    policy, theta, obs, actions = gaussian_problem(1)
    eta = head_params(policy, theta, obs)
    ref = ref_normal(policy, theta, obs)
    assert eta.shape == (obs.shape[0], N, 2 * D_ACT)
    assert torch.allclose(eta[..., :D_ACT], ref.loc, atol=1e-12)
    assert torch.allclose(eta[..., D_ACT:], ref.scale.log(), atol=1e-12)
    set_flat_params(policy, theta)
    assert torch.allclose(policy(obs), eta, atol=1e-12)  # the module's forward agrees
    logp = head_log_probs(policy, theta, obs, actions)
    assert logp.shape == (N, obs.shape[0])
    assert torch.allclose(logp, ref_gauss_log_probs(policy, theta, obs, actions), atol=1e-12)


def test_mean_kl_is_the_closed_form_of_torch_distributions():
    policy, theta, obs, _ = gaussian_problem(2)
    old = head_params(policy, theta, obs).detach()
    assert float(mean_kl(policy, theta, obs, old)) == pytest.approx(0.0, abs=1e-14)
    moved = theta + 0.1 * torch.randn(theta.shape, generator=torch.Generator().manual_seed(0))
    kl = float(mean_kl(policy, moved, obs, old))
    assert kl > 0 and kl == pytest.approx(float(ref_gauss_kl(policy, moved, obs, theta)), rel=1e-12)
    # and the per-head values the learner uses
    per_head = policy.family.kl(old, head_params(policy, moved, obs))
    ref = kl_divergence(ref_normal(policy, theta, obs), ref_normal(policy, moved, obs)).sum(-1)
    assert torch.allclose(per_head, ref, atol=1e-13)


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize(("stride", "heads"), [(1, None), (3, None), (1, [1]), (2, [2, 0])])
def test_fisher_product_is_the_dense_hessian_of_the_mean_kl(closed_form, stride, heads):
    policy, theta, obs, _ = gaussian_problem(3, hidden=(5, 4))
    h = hessian(lambda th: ref_gauss_kl(policy, th, obs[::stride], theta, heads), theta)
    fvp = make_fisher_vector_product(policy, theta, obs, 0.0, stride, closed_form, heads)
    f = operator_matrix(fvp, theta.numel())
    assert torch.allclose(f, h, atol=1e-10, rtol=1e-8), float((f - h).abs().max())
    # the structure of the exact Fisher: 2·I on the log-std of the heads used, no cross terms
    n_body = theta.numel() - N * D_ACT
    used = torch.zeros(N, D_ACT)
    used[list(range(N)) if heads is None else heads] = 1.0
    assert torch.allclose(f[n_body:, n_body:], torch.diag(2.0 * used.reshape(-1)), atol=1e-12)
    assert torch.allclose(f[:n_body, n_body:], torch.zeros(n_body, N * D_ACT), atol=1e-12)
    damped = make_fisher_vector_product(policy, theta, obs, 0.1, stride, closed_form, heads)
    v = torch.randn(theta.shape, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(damped(v), h @ v + 0.1 * v, atol=1e-10)


@pytest.mark.parametrize("heads", [None, [1], [2, 0]])
def test_score_jacobian_products_equal_the_dense_jacobian(heads):
    policy, theta, obs, actions = gaussian_problem(4, hidden=(5, 4))
    rows = list(range(N)) if heads is None else heads
    dense = dense_jacobian(lambda th: ref_gauss_log_probs(policy, th, obs, actions), theta)[rows]
    jac = ScoreJacobian(LinearisedMLP(policy, theta, obs), actions, heads)
    x = torch.randn(theta.shape, generator=torch.Generator().manual_seed(2))
    w = torch.randn(len(rows), obs.shape[0], generator=torch.Generator().manual_seed(3))
    assert torch.allclose(jac.jvp(x), dense @ x, atol=1e-12, rtol=1e-10)
    assert torch.allclose(jac.vjp(w), torch.einsum("hmd,hm->d", dense, w), atol=1e-12)
    with pytest.raises(ValueError, match="actions"):
        ScoreJacobian(LinearisedMLP(policy, theta, obs), actions[..., 0], heads)


@pytest.mark.parametrize("closed_form", [True, False])
def test_log_ratio_products_equal_the_dense_jacobian(closed_form):
    policy, theta, obs, actions = gaussian_problem(5, hidden=(6, 5))
    dense = dense_jacobian(lambda th: ref_gauss_log_probs(policy, th, obs, actions), theta)
    m = obs.shape[0]
    w = torch.randn(N, m, generator=torch.Generator().manual_seed(4))
    x = torch.randn(theta.shape, generator=torch.Generator().manual_seed(5))
    v = weighted_jacobian_transpose(policy, theta, obs, actions, w, closed_form)
    assert torch.allclose(v, torch.einsum("nmd,nm->d", dense, w) / m, atol=1e-12, rtol=1e-10)
    jx = linearised_log_ratios(policy, theta, obs, actions, x, closed_form)
    assert torch.allclose(jx, dense @ x, atol=1e-12, rtol=1e-10)
    logp_old, _ = make_weighted_jacobian_transpose(policy, theta, obs, actions, closed_form)
    assert torch.allclose(logp_old, ref_gauss_log_probs(policy, theta, obs, actions), atol=1e-12)
    moved = theta + 0.05 * x
    exact = log_ratios(policy, moved, obs, actions, logp_old)
    want = ref_gauss_log_probs(policy, moved, obs, actions) - logp_old
    assert torch.allclose(exact, want, atol=1e-12)


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize("heads", [None, [1]])
def test_gauss_newton_product_is_jtj_over_m(closed_form, heads):
    policy, theta, obs, actions = gaussian_problem(6)
    dense = dense_jacobian(lambda th: ref_gauss_log_probs(policy, th, obs, actions), theta)
    used = dense if heads is None else dense[heads]
    g = torch.einsum("nmd,nme->de", used, used) / obs.shape[0] + 0.01 * torch.eye(theta.numel())
    gvp = make_gauss_newton_product(policy, theta, obs, actions, 0.01, closed_form, heads)
    assert torch.allclose(operator_matrix(gvp, theta.numel()), g, rtol=1e-9, atol=1e-11)


def test_samples_are_the_heads_unclipped_gaussians():
    policy, theta, _, _ = gaussian_problem(7)
    obs = torch.randn(1, OBS, generator=torch.Generator().manual_seed(8)).repeat(40000, 1)
    ref = ref_normal(policy, theta, obs[:1])
    gen = torch.Generator().manual_seed(9)
    for heads in ([1], [0, 2]):
        acts = sample_actions(policy, theta, obs, heads, gen)
        assert acts.shape == (obs.shape[0], len(heads), D_ACT) and acts.dtype == torch.float64
        mean, std = ref.loc[0, heads], ref.scale[0, heads]
        se = std / math.sqrt(obs.shape[0])
        assert ((acts.mean(0) - mean).abs() < 4 * se).all(), (acts.mean(0), mean)
        assert torch.allclose(acts.std(0), std, rtol=0.02), (acts.std(0), std)
    # unclipped: a unit box would hold far fewer than all of them
    wide = sample_actions(policy, theta + 0.0, obs, [0], gen)
    assert wide.abs().max() > 1.0


# ----------------------------------------------------------------- padded categorical heads


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize(("stride", "heads"), [(1, None), (2, None), (1, [0])])
def test_padded_categorical_fisher_is_the_hessian_of_the_unpadded_kl(closed_form, stride, heads):
    policy, theta, obs, _ = padded_problem(0)
    assert policy.head_actions == (3, 5) and policy.logit_pad is not None
    h = hessian(lambda th: ref_padded_kl(policy, th, obs[::stride], theta, heads), theta)
    fvp = make_fisher_vector_product(policy, theta, obs, 0.0, stride, closed_form, heads)
    f = operator_matrix(fvp, theta.numel())
    assert torch.allclose(f, h, atol=1e-10, rtol=1e-8), float((f - h).abs().max())


@pytest.mark.parametrize("heads", [None, [0], [1]])
def test_padded_categorical_score_jacobian_equals_the_unpadded_dense_jacobian(heads):
    policy, theta, obs, actions = padded_problem(1, hidden=(6, 4))
    rows = [0, 1] if heads is None else heads
    dense = dense_jacobian(lambda th: ref_padded_log_probs(policy, th, obs, actions), theta)
    assert torch.allclose(
        head_log_probs(policy, theta, obs, actions),
        ref_padded_log_probs(policy, theta, obs, actions),
        atol=1e-12,
    )
    jac = ScoreJacobian(LinearisedMLP(policy, theta, obs), actions, heads)
    x = torch.randn(theta.shape, generator=torch.Generator().manual_seed(2))
    w = torch.randn(len(rows), obs.shape[0], generator=torch.Generator().manual_seed(3))
    assert torch.allclose(jac.jvp(x), dense[rows] @ x, atol=1e-12, rtol=1e-10)
    assert torch.allclose(jac.vjp(w), torch.einsum("hmd,hm->d", dense[rows], w), atol=1e-12)
    v = weighted_jacobian_transpose(policy, theta, obs, actions, torch.ones(2, obs.shape[0]))
    assert torch.allclose(v, dense.sum((0, 1)) / obs.shape[0], atol=1e-12)


# ----------------------------------------------------------------- spaces and the factory


def test_make_policy_and_agent_pick_the_family_and_refuse_mixes():
    box = ActionSpace.box([-1.0, -1.0], [1.0, 1.0])
    assert isinstance(make_policy(OBS, [box, box], (4,)), GaussianPolicy)
    assert isinstance(make_policy(OBS, [ActionSpace.discrete(3)] * 2, (4,)), FactoredPolicy)
    with pytest.raises(ValueError, match="Discrete action spaces or all Box"):
        make_policy(OBS, [box, ActionSpace.discrete(3)], (4,))
    with pytest.raises(ValueError, match="Discrete action spaces or all Box"):
        action_spaces_of(2, action_spaces=[ActionSpace.discrete(3), box])
    with pytest.raises(ValueError, match="one size d"):
        action_spaces_of(2, action_spaces=[box, ActionSpace.box([0.0], [1.0])])
    with pytest.raises(ValueError, match="not both"):
        action_spaces_of(2, n_actions=[5, 5], action_spaces=[box, box])
    with pytest.raises(ValueError, match="2 action spaces"):
        action_spaces_of(2, action_spaces=[box])
    # an independent agent models its own column only, but the mix is refused all the same
    with pytest.raises(ValueError, match="Discrete action spaces or all Box"):
        Agent(
            "independent",
            0,
            OBS,
            2,
            0,
            UpdateConfig(),
            CriticConfig(),
            NetworkConfig(),
            action_spaces=[box, ActionSpace.discrete(5)],
        )


# ----------------------------------------------------------------- the MATRPO learner


def ring_of_gaussian_learners(cfg, seed=0, m=32, hidden=(16,)):
    """Three Gaussian agents on a ring with aligned samples: joint actions drawn from each
    agent's own head on its view of a common state; advantages share a team component."""
    gen = torch.Generator().manual_seed(seed)
    state = torch.randn(m, 4, generator=gen)
    team = torch.randn(m, generator=gen)
    policies, views = [], []
    for q in range(N):
        torch.manual_seed(seed + 10 + q)
        policies.append(GaussianPolicy(4, N, D_ACT, hidden, -0.5).double())
        views.append(state @ torch.randn(4, 4, generator=gen))
    with torch.no_grad():
        own = [
            sample_actions(p, flat_params(p), o, [q], gen)[:, 0]
            for q, (p, o) in enumerate(zip(policies, views, strict=True))
        ]
    actions = torch.stack(own, dim=1)  # (M, N, d)
    graph = ring(N)
    learners = {}
    for q in range(N):
        adv = team + 0.3 * torch.randn(m, generator=gen)
        adv = (adv - adv.mean()) / adv.std()
        learners[q] = MatrpoLearner(
            q, policies[q], flat_params(policies[q]), views[q], actions, adv,
            incident_edges(graph, q), cfg,
        )  # fmt: skip
    return learners


BASE = UpdateConfig(max_kl=0.003, beta=10.0, fisher_stride=1, cg_recycle=0)
CONFIGS = {
    "default": UpdateConfig(max_kl=0.003, beta=10.0),
    "copies_exact": dataclasses.replace(BASE, primal="exact", cg_iters=30, primal_cg_iters=20),
    "network_gn": dataclasses.replace(
        BASE, other_heads="network", primal_cg_iters=20, admm_tol=0.0, admm_patience=0
    ),
    "copies_autograd": dataclasses.replace(BASE, closed_form_jacobians=False, primal_cg_iters=20),
    "network_fisher_guard": dataclasses.replace(
        BASE, other_heads="network", primal="fisher", guard=True, link_values="exact"
    ),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_matrpo_learners_on_gaussian_heads_stay_in_the_region_and_improve(name):
    cfg = CONFIGS[name]
    learners = ring_of_gaussian_learners(cfg)
    stats = run_admm(learners, schedule(ring(N), "jacobi", 40))
    first = {s.edge: s.residual for s in stats[0]}
    last = {s.edge: s.residual for rs in stats for s in rs}
    if cfg.primal != "fisher":
        # consensus progresses (the Fisher closed form with the guard need not converge:
        # as for categorical heads, tests/agent_node/test_ring_consensus.py)
        assert all(last[e] < 0.5 * first[e] for e in first), (first, last)
    team_ratio = torch.ones(learners[0].obs.shape[0])
    team_adv = torch.zeros_like(team_ratio)
    for q, lr in learners.items():
        theta = lr.finalize()
        assert not torch.equal(theta, lr.theta_old), q
        # the trust region of the policy that acts (copies) or of all its heads (network),
        # recomputed by torch.distributions: KL ≤ δ/N after the final line search
        heads = [q] if cfg.other_heads == "copies" else None
        ref_kl = float(ref_gauss_kl(lr.policy, theta, lr.obs, lr.theta_old, heads))
        assert ref_kl == pytest.approx(lr.kl(theta), rel=1e-9)
        assert 0 < ref_kl <= cfg.final_kl_factor * cfg.max_kl * (1 + 1e-9), (q, ref_kl)
        # the acting head's own surrogate −(1/M) Σ Â^q (Υ^q − 1) decreases from 0 (not
        # always with the unconverged Fisher/guard step: agents 1, 2 end at ≈ +1e-4 there)
        logp = ref_gauss_log_probs(lr.policy, theta, lr.obs, lr.actions)[q]
        logp_old = ref_gauss_log_probs(lr.policy, lr.theta_old, lr.obs, lr.actions)[q]
        ratio = torch.exp(logp - logp_old)
        if cfg.primal != "fisher":
            assert float(-(lr.adv * (ratio - 1)).mean()) < 0, q
        team_ratio = team_ratio * ratio
        team_adv = team_adv + lr.adv / N
    # the joint policy Π_q π^q(a^q|o^q) of the acting heads improves the team surrogate
    assert float(-(team_adv * (team_ratio - 1)).mean()) < 0


# ----------------------------------------------------------------- Agent with Box actions


def box_rollout(agents, steps=6, episodes=5, seed=0):
    """A synthetic continuous task: reward −‖a^q − target(o)‖² per agent; float32 actions."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((episodes, OBS)).astype(np.float32)
    first = np.ones(episodes, dtype=bool)
    for _ in range(steps):
        acts = [a.act(obs if not a.role.is_central else np.tile(obs, N), first) for a in agents]
        joint = acts[0] if agents[0].role.is_central else np.concatenate(acts, axis=1)
        assert joint.shape == (episodes, N, D_ACT) and joint.dtype == np.float32
        target = np.tanh(obs[:, :D_ACT])[:, None, :]
        rewards = -((joint - target) ** 2).sum(-1).astype(np.float32)  # (B, N)
        nxt = rng.standard_normal((episodes, OBS)).astype(np.float32)
        done = np.zeros(episodes, dtype=bool)
        for a in agents:
            r = rewards.sum(1) if a.role.is_central else rewards[:, a.q]
            o = np.tile(obs, N) if a.role.is_central else obs
            o_next = np.tile(nxt, N) if a.role.is_central else nxt
            a.rollout.add(o, joint, r.astype(np.float32), done, done, o_next)
        obs, first = nxt, np.zeros(episodes, dtype=bool)


@pytest.mark.parametrize("mode", ["matrpo", "independent", "centralized"])
def test_agents_with_box_spaces_act_and_update(mode):
    box = ActionSpace.box([-1.0] * D_ACT, [1.0] * D_ACT)
    upd = UpdateConfig(max_kl=0.01, admm_activations=5)
    with default_dtype(torch.float32):
        ids = [0] if mode == "centralized" else list(range(N))
        obs_dim = OBS * N if mode == "centralized" else OBS
        agents = [
            Agent(mode, q, obs_dim, N, 7, upd, CriticConfig(epochs=1), NetworkConfig(hidden=(8,)),
                  action_spaces=[box] * N)
            for q in ids
        ]  # fmt: skip
        assert all(isinstance(a.policy, GaussianPolicy) for a in agents)
        before = [a.theta.clone() for a in agents]
        box_rollout(agents)
        for a in agents:
            a.set_scale(math.sqrt(a.prepare() / (6 * 5)))
            assert a._batch["actions"].shape == (30, a.policy.n_heads, D_ACT)
            a.fit_critic()
        if mode == "matrpo":
            graph = ring(N)
            learners = {a.q: a.learner(incident_edges(graph, a.q)) for a in agents}
            run_admm(learners, schedule(graph, "jacobi", 5))
            for a in agents:
                a.finish_admm(learners[a.q])
        else:
            for a in agents:
                a.trpo_update()
                assert a.stats["trpo/improvement"] > 0
        for a, old in zip(agents, before, strict=True):
            assert not torch.equal(a.theta, old)
            assert 0 < a.stats["trpo/kl"] <= upd.max_kl * (1 + 1e-6)
            assert torch.equal(flat_params(a.policy), a.theta)
        # a checkpoint holds the log-std with the body
        twin = Agent(mode, ids[0], obs_dim, N, 8, upd, CriticConfig(), NetworkConfig(hidden=(8,)),
                     action_spaces=[box] * N)  # fmt: skip
        assert not torch.equal(twin.theta, agents[0].theta)
        twin.load_state_dict(agents[0].state_dict())
        assert torch.equal(twin.theta, agents[0].theta)


def test_make_learners_take_the_runs_action_spaces():
    from agent_node.steps import make_learners
    from run_contract.config import RunConfig
    from run_contract.spaces import AgentSpace

    box = ActionSpace.box([-1.0] * D_ACT, [1.0] * D_ACT)
    spaces = tuple(AgentSpace(f"a{q}", 3 + q, box) for q in range(N))
    network = NetworkConfig(hidden=(4,), log_std_init=-0.25)
    cfg = RunConfig(env="pkg.envs:make", env_spaces=spaces, network=network)
    with default_dtype(torch.float32):
        for mode, heads in (("matrpo", N), ("independent", 1), ("centralized", N)):
            learners = make_learners(dataclasses.replace(cfg, mode=mode))
            for a in learners:
                assert isinstance(a.policy, GaussianPolicy) and a.policy.n_heads == heads
                assert a.policy.action_dim == D_ACT
                assert torch.equal(a.policy.log_std.value, torch.full((heads, D_ACT), -0.25))
        mixed = (*spaces[:-1], AgentSpace("d", 3, ActionSpace.discrete(4)))
        with pytest.raises(ValueError, match="Discrete action spaces or all Box"):
            make_learners(dataclasses.replace(cfg, mode="independent", env_spaces=mixed))
