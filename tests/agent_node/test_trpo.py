"""The baseline TRPO step on a problem whose answer is known in closed form."""

from __future__ import annotations

import math

import pytest
import torch

from agent_node.trpo import trpo_step

D = 12


def quadratic_problem(seed: int):
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(D, D, generator=gen)
    fisher = a @ a.T / D + 0.2 * torch.eye(D)
    grad = torch.randn(D, generator=gen)
    return fisher, grad


def test_step_lands_on_the_kl_boundary_along_the_natural_gradient():
    fisher, grad = quadratic_problem(0)
    max_kl = 0.01
    out = trpo_step(
        torch.zeros(D),
        grad,
        lambda v: fisher @ v,
        surrogate=lambda t: float(grad @ t),
        # just inside the model: the full step's KL is δ(1 − 1e-9), not δ up to float rounding
        kl=lambda t: float((1 - 1e-9) * 0.5 * t @ fisher @ t),
        max_kl=max_kl,
        cg_iters=100,
        cg_tol=1e-14,
        shrink=0.5,
        max_backtracks=10,
    )
    nat = torch.linalg.solve(fisher, grad)
    expected = math.sqrt(2 * max_kl / float(nat @ fisher @ nat)) * nat
    assert out.fraction == 1.0
    assert torch.allclose(out.theta, expected, atol=1e-8)
    assert out.kl == pytest.approx(max_kl, rel=1e-6)
    assert out.improvement > 0


def test_line_search_backtracks_and_rejects():
    fisher, grad = quadratic_problem(1)

    def kl(t):
        return float(0.5 * t @ fisher @ t)

    # a surrogate that only improves for small steps: backtracking finds one
    nat = torch.linalg.solve(fisher, grad)
    full = math.sqrt(2 * 0.01 / float(nat @ fisher @ nat)) * nat

    def surrogate(t):
        s = float(grad @ t)
        return s - 10 * s * s / float(grad @ full)

    out = trpo_step(
        torch.zeros(D), grad, lambda v: fisher @ v, surrogate, kl, 0.01, 100, 1e-14, 0.5, 10
    )
    assert 0 < out.fraction < 1 and out.improvement > 0
    # a surrogate that never improves: the old parameters are kept
    theta0 = torch.ones(D)
    out = trpo_step(
        theta0,
        grad,
        lambda v: fisher @ v,
        lambda t: -float((t - 1) @ (t - 1)),
        lambda t: kl(t - 1),
        0.01,
        100,
        1e-14,
        0.5,
        5,
    )
    assert out.fraction == 0.0 and torch.equal(out.theta, theta0)


def test_kl_estimate_lands_inside_the_bound_where_halving_falls_short():
    """An exact KL twice the quadratic model: the full step is outside (2δ). Halving accepts
    fraction 1/2 (KL δ/2); the estimate tries 0.98·sqrt(1/2), KL 0.98²·δ (closed form)."""
    fisher, grad = quadratic_problem(2)
    max_kl = 0.01

    def run(kl_estimate: bool):
        return trpo_step(
            torch.zeros(D),
            grad,
            lambda v: fisher @ v,
            surrogate=lambda t: float(grad @ t),
            kl=lambda t: float(t @ fisher @ t),  # 2 × ½tᵀFt
            max_kl=max_kl,
            cg_iters=100,
            cg_tol=1e-14,
            shrink=0.5,
            max_backtracks=10,
            kl_estimate=kl_estimate,
        )

    halving, estimate = run(False), run(True)
    assert halving.fraction == 0.5 and halving.kl == pytest.approx(max_kl / 2, rel=1e-6)
    assert estimate.fraction == pytest.approx(0.98 * math.sqrt(0.5), rel=1e-12)
    assert estimate.kl == pytest.approx(0.98**2 * max_kl, rel=1e-6)
    assert torch.allclose(estimate.theta, estimate.fraction / halving.fraction * halving.theta)


def test_kl_estimate_is_not_used_when_the_surrogate_fails():
    """A full step inside the KL whose surrogate does not improve: both searches halve. The
    exact KL is half the quadratic model, so the full step's KL is δ/2, not δ up to rounding
    (on an AVX-512 CPU ½ tᵀFt of the full step came out above δ, and the estimate was tried)."""
    fisher, grad = quadratic_problem(3)
    nat = torch.linalg.solve(fisher, grad)
    full = math.sqrt(2 * 0.01 / float(nat @ fisher @ nat)) * nat

    def surrogate(t):
        s = float(grad @ t)
        return s - 1.5 * s * s / float(grad @ full)  # improves only below fraction 2/3

    outs = [
        trpo_step(
            torch.zeros(D),
            grad,
            lambda v: fisher @ v,
            surrogate,
            lambda t: float(0.25 * t @ fisher @ t),
            0.01,
            100,
            1e-14,
            0.5,
            10,
            kl_estimate=flag,
        )
        for flag in (False, True)
    ]
    assert outs[0].fraction == outs[1].fraction == 0.5
    assert outs[0].kl == pytest.approx(0.01 / 8, rel=1e-6)  # ¼ (½)² tᵀFt of the full step
    assert torch.equal(outs[0].theta, outs[1].theta)


def linear_policy_problem(seed: int, d: int, adv: torch.Tensor) -> tuple:
    """A TrustRegionProblem with a quadratic KL ½(θ−θ₀)ᵀF(θ−θ₀) and log-ratio X(θ−θ₀), and
    its dense parts (θ₀, F, X)."""
    from agent_node.trpo import TrustRegionProblem

    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(d, d, generator=gen, dtype=torch.float64)
    fisher = a @ a.T / d + 0.3 * torch.eye(d, dtype=torch.float64)
    x = torch.randn(adv.numel(), d, generator=gen, dtype=torch.float64) / d
    theta0 = torch.randn(d, generator=gen, dtype=torch.float64)
    problem = TrustRegionProblem(
        theta=theta0,
        grad=x.T @ adv / adv.numel(),
        fvp=lambda v: fisher @ v,
        log_ratio=lambda t: x @ (t - theta0),
        adv=adv,
        kl=lambda t: float(0.5 * (t - theta0) @ fisher @ (t - theta0)),
    )
    return problem, (theta0, fisher, x)


def test_joint_problem_is_the_product_policy_s_problem_against_dense_blocks():
    """The product of independent policies: block-diagonal Fisher, summed log-ratios and KLs,
    stacked gradients; one trpo_step on it bounds the sum of the KLs and lands where the dense
    block-diagonal natural gradient does."""
    from agent_node.trpo import joint_problem

    m, sizes = 40, (5, 3, 4)
    adv = torch.randn(m, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    made = [linear_policy_problem(s, d, adv) for s, d in enumerate(sizes)]
    joint = joint_problem([p for p, _ in made])
    theta0 = torch.cat([t for _, (t, _, _) in made])
    fisher = torch.block_diag(*[f for _, (_, f, _) in made])
    x = torch.cat([xq for _, (_, _, xq) in made], dim=1)  # log π_joint ratio = Σ_q X_q δθ_q
    v = torch.randn(sum(sizes), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    assert torch.equal(joint.theta, theta0)
    assert torch.allclose(joint.fvp(v), fisher @ v, atol=1e-12)
    assert torch.allclose(joint.log_ratio(theta0 + v), x @ v, atol=1e-12)
    assert joint.kl(theta0 + v) == pytest.approx(float(0.5 * v @ fisher @ v), rel=1e-12)
    # the surrogate's gradient at θ_old, by autograd of the product's surrogate
    t = theta0.clone().requires_grad_(True)
    (torch.exp(x @ (t - theta0)) * adv).mean().backward()
    assert torch.allclose(joint.grad, t.grad, atol=1e-12)

    max_kl = 0.01
    out = trpo_step(joint.theta, joint.grad, joint.fvp, joint.surrogate, joint.kl, max_kl,
                    100, 1e-14, 0.5, 10)  # fmt: skip
    nat = torch.linalg.solve(fisher, t.grad)
    full = math.sqrt(2 * max_kl / float(nat @ fisher @ nat)) * nat
    assert out.fraction > 0
    assert torch.allclose(out.theta, theta0 + out.fraction * full, atol=1e-9)
    kls = [p.kl(part) for (p, _), part in zip(made, out.theta.split(sizes), strict=True)]
    assert sum(kls) == pytest.approx(out.kl, rel=1e-9) and out.kl <= max_kl
    # each policy's share is positive: the one step moves every factor
    assert all(k > 0 for k in kls)

    other = linear_policy_problem(5, 2, adv + 1)[0]
    with pytest.raises(ValueError, match="one advantage"):
        joint_problem([made[0][0], other])
    with pytest.raises(ValueError):
        joint_problem([])
