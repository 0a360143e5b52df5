"""The closed-form ADMM step against an independent solve of problem (28); the link update."""

from __future__ import annotations

import pytest
import torch
from torch.autograd.functional import hessian, jacobian

from agent_node.admm import (
    admm_primal_step,
    admm_weights,
    backtracking_guard,
    link_update,
    local_lagrangian,
)

from .conftest import bisect_multiplier

N, M, D, L = 3, 40, 30, 2


def explicit_problem(seed: int):
    """Random full-rank Jacobians Jⁿ (M, D), advantages and link state of an agent with L links."""
    gen = torch.Generator().manual_seed(seed)
    jac = torch.randn(N, M, D, generator=gen) / 3
    adv = torch.randn(M, generator=gen)
    y = torch.randn(L, N, M, generator=gen) * 0.3
    z = torch.randn(L, N, M, generator=gen) * 0.1
    signs = torch.tensor([1.0, -1.0])
    return jac, adv, y, z, signs


def lagrangian_of_x(jac, adv, y, z, signs, beta):
    """Eq. (27) for one agent, written directly from the paper with explicit matrices."""

    def f(x):
        jx = jac @ x  # (N, M)
        total = -sum(adv @ jx[n] for n in range(N))
        for e in range(L):
            for n in range(N):
                gap = signs[e] * jx[n] - z[e, n]
                total = total + y[e, n] @ gap + beta / 2 * gap @ gap
        return total / M

    return f


def reference_step(jac, adv, y, z, signs, beta, max_kl):
    """Solve min L(x) s.t. ½xᵀHx ≤ δ/N by bisection on the multiplier λ ≥ 0."""
    h = torch.einsum("nmd,nme->de", jac, jac) / M
    f = lagrangian_of_x(jac, adv, y, z, signs, beta)
    zero = torch.zeros(D)
    g = jacobian(f, zero)
    q = hessian(f, zero)

    return bisect_multiplier(lambda lam: torch.linalg.solve(q + lam * h, -g), h, max_kl)


def closed_form(jac, adv, y, z, signs, beta, max_kl):
    h = torch.einsum("nmd,nme->de", jac, jac) / M
    w = admm_weights(adv, y, z, signs, beta)
    v = torch.einsum("nmd,nm->d", jac, w) / M
    s = torch.linalg.solve(h, v)
    return admm_primal_step(float(v @ s), s, L, beta, max_kl), h


def test_weights_match_the_papers_expression():
    jac, adv, y, z, signs = explicit_problem(0)
    w = admm_weights(adv, y, z, signs, beta=2.0)
    for n in range(N):
        ref = adv - sum(signs[e] * y[e, n] for e in range(L))
        ref = ref + 2.0 * sum(signs[e] * z[e, n] for e in range(L))
        assert torch.allclose(w[n], ref)


def test_primal_step_on_the_boundary_when_multiplier_positive():
    jac, adv, y, z, signs = explicit_problem(1)
    beta, max_kl = 0.5, 1e-3
    step, h = closed_form(jac, adv, y, z, signs, beta, max_kl)
    x_ref, lam_ref = reference_step(jac, adv, y, z, signs, beta, max_kl)
    assert lam_ref > 0 and step.on_boundary
    assert float(0.5 * step.x @ h @ step.x) == pytest.approx(max_kl, rel=1e-9)
    assert torch.allclose(step.x, x_ref, atol=1e-9, rtol=1e-7)
    assert step.multiplier == pytest.approx(lam_ref, rel=1e-6)


def test_primal_step_inside_when_penalty_dominates():
    jac, adv, y, z, signs = explicit_problem(2)
    beta, max_kl = 5.0, 10.0
    step, h = closed_form(jac, adv, y, z, signs, beta, max_kl)
    x_ref, lam_ref = reference_step(jac, adv, y, z, signs, beta, max_kl)
    assert lam_ref == 0.0 and not step.on_boundary and step.multiplier == 0.0
    assert float(0.5 * step.x @ h @ step.x) < max_kl
    assert torch.allclose(step.x, x_ref, atol=1e-9, rtol=1e-7)


@pytest.mark.parametrize(
    ("n_links", "beta", "max_kl"), [(1, 0.0, 0.1), (0, 1.0, 0.1), (1, 1.0, 0.0), (2, -1.0, 0.1)]
)
def test_primal_step_validates_arguments(n_links, beta, max_kl):
    v = torch.ones(3)
    with pytest.raises(ValueError) as caught:
        admm_primal_step(1.0, v, n_links, beta, max_kl)
    assert str(caught.value).endswith(f"got {n_links}, {beta}, {max_kl}")
    admm_primal_step(1.0, v, max(n_links, 1), abs(beta) or 1.0, max_kl or 0.1)  # valid: runs


def test_link_update_keeps_z_antisymmetric_and_y_identical_exactly():
    gen = torch.Generator().manual_seed(7)
    beta = 1.3
    y = torch.randn(N, M, generator=gen)
    r_i, r_j = torch.randn(N, M, generator=gen), torch.randn(N, M, generator=gen)
    z_i, y_i = link_update(y, r_i, r_j, beta)
    z_j, y_j = link_update(y.clone(), r_j, r_i, beta)
    assert torch.equal(z_i, -z_j)
    assert torch.equal(y_i, y_j)
    # the paper's form with both endpoints' duals: ν = ½Σ(y + βr), z = (y − ν)/β + r
    nu = 0.5 * (y + beta * r_i + y + beta * r_j)
    assert torch.allclose(y_i, nu, atol=1e-12)
    assert torch.allclose(z_i, (y - nu) / beta + r_i, atol=1e-12)
    # and bit for bit what the two-dual form gave with y_own = y_other (the earlier code)
    assert torch.equal(y_i, 0.5 * (y + y) + (0.5 * beta) * (r_i + r_j))
    assert torch.equal(z_i, 0.5 * ((y - y) / beta + (r_i - r_j)))


def test_local_lagrangian_equals_explicit_formula_at_jx():
    jac, adv, y, z, signs = explicit_problem(3)
    x = torch.randn(D, generator=torch.Generator().manual_seed(8)) * 0.1
    f = lagrangian_of_x(jac, adv, y, z, signs, 0.7)
    assert local_lagrangian(adv, jac @ x, y, z, signs, 0.7) == pytest.approx(float(f(x)))


def test_backtracking_guard_shrinks_and_never_freezes_on_the_merit():
    theta_old, x, prev = torch.zeros(2), torch.tensor([4.0, 0.0]), torch.zeros(2)

    def kl(t):
        return float(t @ t)

    def merit(t):
        return float(-(t[0]))

    out = backtracking_guard(
        theta_old, x, prev, merit, kl, max_kl=1.0, kl_factor=1.5, shrink=0.5, max_backtracks=10
    )
    assert out.fraction == 0.25 and torch.equal(out.theta, torch.tensor([1.0, 0.0]))
    assert out.merit_ok
    # every try makes the merit worse: the first try inside the KL is still taken, so the
    # primal moves while the duals integrate the residual
    worse = backtracking_guard(theta_old, x, prev, lambda t: float(t[0]), kl, 1.0, 1.5, 0.5, 5)
    assert worse.fraction == 0.25 and torch.equal(worse.theta, torch.tensor([1.0, 0.0]))
    assert not worse.merit_ok and worse.kl == 1.0
    # the first default kept θ_prev then (guard_keeps_previous)
    kept = backtracking_guard(theta_old, x, prev, lambda t: float(t[0]), kl, 1.0, 1.5, 0.5, 5, True)
    assert kept.fraction == 0.0 and torch.equal(kept.theta, prev)
    # only when no try is inside the KL does θ stay where it was
    outside = backtracking_guard(theta_old, x, prev, merit, kl, 1.0, 1.5, 0.5, 2)
    assert outside.fraction == 0.0 and torch.equal(outside.theta, prev)


def test_backtracking_guard_backtracks_from_the_current_iterate():
    """Shrinking runs from θ_prev towards the proposal θ_old + x, not towards θ_old."""
    theta_old, prev, x = torch.zeros(2), torch.tensor([1.0, 0.0]), torch.tensor([4.0, 0.0])

    def merit(t):
        return float((t[0] - 1.5) ** 2)

    out = backtracking_guard(theta_old, x, prev, merit, lambda t: 0.0, 1.0, 1.5, 0.5, 10)
    # proposal (4, 0) and (2.5, 0) are worse than θ_prev's 0.25; (1.75, 0) is better
    assert out.fraction == 0.25
    assert torch.allclose(out.theta, torch.tensor([1.75, 0.0]))
