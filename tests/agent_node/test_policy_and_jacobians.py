"""Policy plumbing, log-ratios, Jx (JVP) and V = (1/M) Σ Jᵀw (VJP) against explicit Jacobians."""

from __future__ import annotations

import pytest
import torch
from torch.autograd.functional import jacobian

from agent_node.log_ratio import (
    linearised_log_ratios,
    log_ratios,
    weighted_jacobian_transpose,
)
from agent_node.policy import (
    Critic,
    flat_params,
    head_log_probs,
    sample_actions,
    set_flat_params,
)

from .conftest import N_HEADS, tiny_problem


def explicit_jacobian(policy, theta, obs, actions):
    """(N, M, D) d log π(aⁿ_m|o_m) / dθ, by autograd's dense Jacobian."""
    return jacobian(lambda th: head_log_probs(policy, th, obs, actions), theta)


def test_flat_params_round_trip_changes_outputs():
    policy, theta, obs, _ = tiny_problem()
    before = policy(obs).detach().clone()
    new = theta + 0.1 * torch.randn_like(theta)
    set_flat_params(policy, new)
    assert torch.equal(flat_params(policy), new)
    assert not torch.allclose(policy(obs), before)
    set_flat_params(policy, theta)
    assert torch.allclose(policy(obs), before)


def test_head_log_probs_match_categorical_per_head():
    policy, theta, obs, actions = tiny_problem()
    logp = head_log_probs(policy, theta, obs, actions)
    logits = policy(obs)
    assert logp.shape == (N_HEADS, obs.shape[0])
    for n in range(N_HEADS):
        ref = torch.distributions.Categorical(logits=logits[:, n]).log_prob(actions[:, n])
        assert torch.allclose(logp[n], ref, atol=1e-12)


def test_acting_uses_own_head_distribution():
    policy, theta, _, _ = tiny_problem()
    obs = torch.randn(1, 4).repeat(20000, 1)
    gen = torch.Generator().manual_seed(3)
    for head in range(N_HEADS):
        acts = sample_actions(policy, theta, obs, [head], gen)[:, 0]
        freq = torch.bincount(acts, minlength=5).double() / acts.numel()
        probs = torch.softmax(policy(obs[:1])[0, head], -1).detach()
        assert torch.allclose(freq, probs, atol=0.015), (head, freq, probs)


def test_critic_shape():
    critic = Critic(4, (8,)).double()
    assert critic(torch.randn(7, 4)).shape == (7,)


@pytest.mark.parametrize("closed_form", [True, False])
def test_vjp_equals_explicit_sum_of_jacobian_transposes(closed_form):
    policy, theta, obs, actions = tiny_problem(1, hidden=(6, 5))  # two hidden layers
    w = torch.randn(N_HEADS, obs.shape[0])
    jac = explicit_jacobian(policy, theta, obs, actions)
    reference = torch.einsum("nmd,nm->d", jac, w) / obs.shape[0]
    v = weighted_jacobian_transpose(policy, theta, obs, actions, w, closed_form)
    assert torch.allclose(v, reference, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("closed_form", [True, False])
def test_jvp_equals_explicit_jacobian_times_x(closed_form):
    policy, theta, obs, actions = tiny_problem(2, hidden=(6, 5))
    x = torch.randn_like(theta)
    jac = explicit_jacobian(policy, theta, obs, actions)
    jx = linearised_log_ratios(policy, theta, obs, actions, x, closed_form)
    assert torch.allclose(jx, jac @ x, atol=1e-12, rtol=1e-10)


def test_exact_log_ratio_and_linearisation_agree_to_second_order():
    policy, theta, obs, actions = tiny_problem(3)
    logp_old = head_log_probs(policy, theta, obs, actions).detach()
    direction = torch.randn_like(theta)
    errors = []
    # small steps: SELU has a kink at 0, and a crossing would break the Taylor argument
    for eps in (1e-3, 5e-4, 2.5e-4):
        x = eps * direction
        exact = log_ratios(policy, theta + x, obs, actions, logp_old)
        linear = linearised_log_ratios(policy, theta, obs, actions, x)
        errors.append(float((exact - linear).norm()))
    # halving the step must quarter the error (second order), within tolerance
    for big, small in zip(errors, errors[1:], strict=False):
        assert 3.5 < big / small < 4.5, errors
    assert log_ratios(policy, theta, obs, actions, logp_old).abs().max() == 0


def test_linearised_mlp_logits_and_layer_check():
    from agent_node.linearised import LinearisedMLP
    from agent_node.policy import FactoredPolicy

    policy, theta, obs, _ = tiny_problem(4, hidden=(6, 5))
    lin = LinearisedMLP(policy, theta, obs)
    assert torch.allclose(lin.logits, policy(obs), atol=1e-12)
    policy.body[1] = torch.nn.ReLU()
    with pytest.raises(TypeError, match="SELU"):
        LinearisedMLP(policy, theta, obs)
    assert isinstance(FactoredPolicy(2, 1, 2, ()).body[0], torch.nn.Linear)


@pytest.mark.parametrize("heads", [None, [1], [2, 0]])
def test_score_jacobian_products_equal_the_explicit_jacobian_of_its_heads(heads):
    from agent_node.linearised import LinearisedMLP, ScoreJacobian

    policy, theta, obs, actions = tiny_problem(5, hidden=(6, 5))
    rows = list(range(N_HEADS)) if heads is None else heads
    dense = explicit_jacobian(policy, theta, obs, actions)[rows]  # (H, M, D)
    jac = ScoreJacobian(LinearisedMLP(policy, theta, obs), actions, heads)
    assert jac.heads == tuple(rows)
    x = torch.randn_like(theta)
    w = torch.randn(len(rows), obs.shape[0])
    assert torch.allclose(jac.jvp(x), dense @ x, atol=1e-12, rtol=1e-10)
    assert torch.allclose(jac.vjp(w), torch.einsum("hmd,hm->d", dense, w), atol=1e-12)


def test_score_jacobian_refuses_bad_heads_and_shapes():
    from agent_node.linearised import LinearisedMLP, ScoreJacobian

    policy, theta, obs, actions = tiny_problem(6)
    lin = LinearisedMLP(policy, theta, obs)
    for heads in ([], [N_HEADS], [-1]):
        with pytest.raises(ValueError, match="subset"):
            ScoreJacobian(lin, actions, heads)
    with pytest.raises(ValueError, match="actions"):
        ScoreJacobian(lin, actions[:, :1])
    with pytest.raises(ValueError, match="weights"):
        ScoreJacobian(lin, actions, [0]).vjp(torch.zeros(N_HEADS, obs.shape[0]))
