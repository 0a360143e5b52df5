"""Fisher-vector products against the explicit KL Hessian; CG against a dense solve."""

from __future__ import annotations

import pytest
import torch
from torch.autograd.functional import hessian

from agent_node.cg import conjugate_gradient
from agent_node.fisher import fisher_vector_product, make_fisher_vector_product, mean_kl
from agent_node.policy import head_logits

from .conftest import tiny_problem


def explicit_kl_hessian(policy, theta, obs):
    logits_old = head_logits(policy, theta, obs).detach()
    return hessian(lambda th: mean_kl(policy, th, obs, logits_old), theta)


def test_mean_kl_is_zero_at_old_and_positive_elsewhere():
    policy, theta, obs, _ = tiny_problem()
    logits_old = head_logits(policy, theta, obs).detach()
    assert float(mean_kl(policy, theta, obs, logits_old)) == pytest.approx(0.0, abs=1e-14)
    moved = theta + 0.05 * torch.randn_like(theta)
    kl = float(mean_kl(policy, moved, obs, logits_old))
    # independent: sum of per-head Categorical KLs, averaged over samples
    p = torch.distributions.Categorical(logits=logits_old)
    q = torch.distributions.Categorical(logits=head_logits(policy, moved, obs))
    assert kl == pytest.approx(float(torch.distributions.kl_divergence(p, q).sum(-1).mean()))
    assert kl > 0


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize("stride", [1, 3])
def test_fvp_equals_explicit_kl_hessian_times_v(stride, closed_form):
    policy, theta, obs, _ = tiny_problem(4, hidden=(5, 4))
    damping = 0.1
    h = explicit_kl_hessian(policy, theta, obs[::stride])
    for seed in range(3):
        v = torch.randn(theta.shape, generator=torch.Generator().manual_seed(seed))
        fv = fisher_vector_product(policy, theta, obs, v, damping, stride, closed_form)
        assert torch.allclose(fv, h @ v + damping * v, atol=1e-10, rtol=1e-8)


def test_fvp_operator_is_reusable_and_linear():
    policy, theta, obs, _ = tiny_problem(5)
    fvp = make_fisher_vector_product(policy, theta, obs, damping=0.0)
    a, b = torch.randn_like(theta), torch.randn_like(theta)
    assert torch.allclose(fvp(a + 2 * b), fvp(a) + 2 * fvp(b), atol=1e-12)
    assert torch.dot(a, fvp(b)) == pytest.approx(float(torch.dot(b, fvp(a))))


def random_spd(d: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(d, d, generator=gen)
    return a @ a.T / d + 0.1 * torch.eye(d)


def test_cg_equals_dense_solve():
    h = random_spd(60, 0)
    b = torch.randn(60, generator=torch.Generator().manual_seed(1))
    out = conjugate_gradient(lambda v: h @ v, b, iters=200, tol=1e-13)
    assert torch.allclose(out.x, torch.linalg.solve(h, b), atol=1e-6, rtol=0)
    assert out.residual < 1e-12
    assert torch.linalg.vector_norm(b - h @ out.x) / torch.linalg.vector_norm(b) < 1e-10


def test_cg_on_the_fisher_equals_dense_solve():
    policy, theta, obs, _ = tiny_problem(6)
    damping = 0.05
    h = explicit_kl_hessian(policy, theta, obs) + damping * torch.eye(theta.numel())
    b = torch.randn_like(theta)
    fvp = make_fisher_vector_product(policy, theta, obs, damping)
    out = conjugate_gradient(fvp, b, iters=400, tol=1e-14)
    assert torch.allclose(out.x, torch.linalg.solve(h, b), atol=1e-6, rtol=0)


def test_cg_warm_start_saves_iterations_and_reports_residual():
    h = random_spd(60, 2)
    b = torch.randn(60, generator=torch.Generator().manual_seed(3))
    exact = torch.linalg.solve(h, b)
    cold = conjugate_gradient(lambda v: h @ v, b, iters=200, tol=1e-8)
    near = exact + 1e-6 * torch.randn(60, generator=torch.Generator().manual_seed(4))
    warm = conjugate_gradient(lambda v: h @ v, b, iters=200, tol=1e-8, x0=near)
    assert warm.iterations < cold.iterations
    assert torch.allclose(warm.x, exact, atol=1e-6)
    assert conjugate_gradient(lambda v: h @ v, b, iters=200, tol=1e-8, x0=exact).iterations == 0
    few = conjugate_gradient(lambda v: h @ v, b, iters=2)
    true_res = float(torch.linalg.vector_norm(b - h @ few.x) / torch.linalg.vector_norm(b))
    assert few.iterations == 2 and few.residual == pytest.approx(true_res, rel=1e-6)
    assert few.residual > 1e-3
