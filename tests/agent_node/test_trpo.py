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
        kl=lambda t: float(0.5 * t @ fisher @ t),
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
    """A full step inside the KL whose surrogate does not improve: both searches halve."""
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
            lambda t: float(0.5 * t @ fisher @ t),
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
    assert torch.equal(outs[0].theta, outs[1].theta)
