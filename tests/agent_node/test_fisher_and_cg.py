"""Fisher-vector products against the explicit KL Hessian; CG, the sample-space Gauss-Newton
CG and the recyclers against dense solves."""

from __future__ import annotations

import pytest
import torch
from torch.autograd.functional import hessian

from agent_node.cg import (
    GaussNewtonRecycler,
    KrylovRecycler,
    conjugate_gradient,
    gauss_newton_cg,
)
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


def test_cg_with_known_product_of_the_warm_start_takes_the_same_path():
    h = random_spd(40, 5)
    b = torch.randn(40, generator=torch.Generator().manual_seed(6))
    x0 = torch.randn(40, generator=torch.Generator().manual_seed(7))
    products = []
    plain = conjugate_gradient(lambda v: h @ v, b, iters=5, x0=x0)
    known = conjugate_gradient(
        lambda v: h @ v,
        b,
        iters=5,
        x0=x0,
        hx0=h @ x0,
        record=lambda p, hp: products.append((p, hp)),
    )
    assert torch.allclose(plain.x, known.x, atol=1e-10) and known.iterations == 5
    assert len(products) == 5 and all(torch.allclose(h @ p, hp) for p, hp in products)
    assert torch.allclose(known.hx, h @ known.x, atol=1e-8)  # CG's tracked H x is H x


def test_krylov_recycler_gives_the_dense_galerkin_solution_and_beats_the_warm_start():
    d, k = 50, 8
    h = random_spd(d, 8)
    gen = torch.Generator().manual_seed(9)
    recycler = KrylovRecycler(size=k)
    assert recycler.initial_guess(torch.ones(d)) is None
    basis = torch.randn(k + 3, d, generator=gen)
    for p in basis:
        recycler.add(3.0 * p, 3.0 * (h @ p))  # scaling must not matter
    assert len(recycler) == k  # the oldest three left
    b = torch.randn(d, generator=gen)
    x0, hx0 = recycler.initial_guess(b)
    # independent dense reference: minimise the H-norm error over span(last k directions)
    p = basis[-k:].T  # (d, k)
    ref = p @ torch.linalg.solve(p.T @ h @ p, p.T @ b)
    assert torch.allclose(x0, ref, atol=1e-8) and torch.allclose(hx0, h @ ref, atol=1e-8)
    exact = torch.linalg.solve(h, b)

    def h_error(x):
        e = x - exact
        return float(e @ h @ e)

    # the span holds any one remembered direction, so the projection is never worse than it
    assert h_error(x0) <= min(h_error(c * basis[-1]) for c in (0.0, 0.5, 1.0, 2.0)) + 1e-12


def test_recycled_solves_of_slowly_changing_systems_need_fewer_products():
    d = 80
    h = random_spd(d, 10)
    gen = torch.Generator().manual_seed(11)
    b = torch.randn(d, generator=gen)
    recycler = KrylovRecycler(size=30)
    warm_x = None
    spent = {"warm": 0, "recycled": 0}
    for _ in range(12):
        b = b + 0.05 * torch.randn(d, generator=gen)
        warm = conjugate_gradient(lambda v: h @ v, b, iters=100, tol=1e-3, x0=warm_x)
        warm_x = warm.x
        spent["warm"] += warm.iterations + 1  # + the warm start's residual product
        guess = recycler.initial_guess(b)
        x0, hx0 = guess if guess is not None else (None, None)
        rec = conjugate_gradient(
            lambda v: h @ v, b, iters=100, tol=1e-3, x0=x0, hx0=hx0, record=recycler.add
        )
        recycler.add(rec.x, rec.hx)
        spent["recycled"] += rec.iterations
        for out in (warm, rec):
            true = torch.linalg.vector_norm(b - h @ out.x) / torch.linalg.vector_norm(b)
            assert float(true) <= 1.01e-3
    assert spent["recycled"] < spent["warm"], spent


class DenseJacobian:
    """An explicit J (H, M, D) with counted products: the reference for `gauss_newton_cg`."""

    def __init__(self, heads: int = 2, samples: int = 30, dim: int = 12, seed: int = 0) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.j = torch.randn(heads, samples, dim, generator=gen, dtype=torch.float64)
        self.m = samples
        self.calls = {"jvp": 0, "vjp": 0}

    def jvp(self, x):
        self.calls["jvp"] += 1
        return torch.einsum("hmd,d->hm", self.j, x)

    def vjp(self, w):
        self.calls["vjp"] += 1
        return torch.einsum("hmd,hm->d", self.j, w)

    def h(self, damping):
        g = torch.einsum("hmd,hme->de", self.j, self.j) / self.m
        return g + damping * torch.eye(g.shape[0], dtype=g.dtype)

    def v(self, w):
        return torch.einsum("hmd,hm->d", self.j, w) / self.m


def krylov_reference(h: torch.Tensor, v: torch.Tensor, k: int, x0: torch.Tensor | None):
    """CG's k-th iterate, independently: the minimiser of ½xᵀHx − vᵀx over x₀ + K_k, the
    Krylov space of r₀ = v − Hx₀ (the Galerkin projection onto an orthonormal basis of
    [r₀, Hr₀, ..., H^{k−1}r₀], by dense linear algebra)."""
    x0 = torch.zeros_like(v) if x0 is None else x0
    r0 = v - h @ x0
    basis = [r0]
    for _ in range(k - 1):
        basis.append(h @ basis[-1])
    q, _ = torch.linalg.qr(torch.stack(basis, dim=1))
    return x0 + q @ torch.linalg.solve(q.T @ h @ q, q.T @ r0)


@pytest.mark.parametrize("iters", [1, 2, 5])
@pytest.mark.parametrize("start", ["zero", "warm"])
def test_gauss_newton_cg_takes_cgs_path_on_the_dense_system_with_two_products_per_direction(
    iters, start
):
    jac, eps = DenseJacobian(seed=1), 1e-2
    gen = torch.Generator().manual_seed(2)
    w = torch.randn(2, jac.m, generator=gen, dtype=torch.float64)
    h, v = jac.h(eps), jac.v(w)
    x0 = torch.randn(12, generator=gen, dtype=torch.float64) if start == "warm" else None
    image0 = None if x0 is None else torch.einsum("hmd,d->hm", jac.j, x0)
    out = gauss_newton_cg(jac.jvp, jac.vjp, w, eps, iters, tol=0.0, x0=x0, image0=image0)
    ref = conjugate_gradient(lambda p: h @ p, v, iters, tol=0.0, x0=x0)
    assert out.iterations == ref.iterations == iters
    assert torch.allclose(out.x, ref.x, rtol=1e-9, atol=1e-12)
    # and both are CG's truncated iterate, computed without CG
    krylov = krylov_reference(h, v, iters, x0)
    assert torch.allclose(out.x, krylov, rtol=1e-7, atol=1e-10)
    assert torch.allclose(ref.x, krylov, rtol=1e-7, atol=1e-10)
    assert torch.allclose(out.image, torch.einsum("hmd,d->hm", jac.j, out.x), atol=1e-10)
    # r₀ is one VJP; each direction a JVP, each but the last a VJP: 2·iters, not 1 + 2·iters
    # (+ ‖V‖ for the stop, from a start with more than one direction)
    assert jac.calls == {"jvp": iters, "vjp": iters + (start == "warm" and iters > 1)}
    assert out.residual != out.residual  # NaN: stopped at the cap, its residual not computed


def test_gauss_newton_cg_converges_to_the_dense_solution_and_reports_the_residual_on_tol():
    jac, eps = DenseJacobian(seed=3), 1e-2
    w = torch.randn(2, jac.m, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    h, v = jac.h(eps), jac.v(w)
    full = gauss_newton_cg(jac.jvp, jac.vjp, w, eps, iters=100, tol=1e-10)
    assert full.iterations <= 13  # 12 unknowns (+1 for rounding)
    assert torch.allclose(full.x, torch.linalg.solve(h, v), rtol=1e-7, atol=1e-10)
    loose = gauss_newton_cg(jac.jvp, jac.vjp, w, eps, iters=100, tol=0.3)
    true = torch.linalg.vector_norm(v - h @ loose.x) / torch.linalg.vector_norm(v)  # x₀ = 0
    assert 1 <= loose.iterations < full.iterations
    assert loose.residual == pytest.approx(float(true), rel=1e-6) and loose.residual <= 0.3
    # a start at the solution needs no direction, as conjugate_gradient's
    exact = torch.linalg.solve(h, v)
    image = torch.einsum("hmd,d->hm", jac.j, exact)
    done = gauss_newton_cg(jac.jvp, jac.vjp, w, eps, 5, 1e-6, x0=exact, image0=image)
    assert done.iterations == 0 and torch.equal(done.x, exact) and done.residual <= 1e-6
    ref = conjugate_gradient(lambda p: h @ p, v, 5, 1e-6, x0=exact)
    assert ref.iterations == 0
    # with one direction from a start the stop is not tested: the direction is taken
    once = gauss_newton_cg(jac.jvp, jac.vjp, w, eps, 1, 1e-6, x0=exact, image0=image)
    assert once.iterations == 1 and torch.allclose(once.x, exact, atol=1e-9)
    zero = gauss_newton_cg(jac.jvp, jac.vjp, torch.zeros_like(w), eps, 3)
    assert zero.iterations == 0 and zero.residual == 0.0 and not zero.x.any()


def test_gauss_newton_cg_from_an_exact_start_or_a_null_direction_takes_no_nan_step():
    """r₀ = 0 from a start (e.g. a zero solution and zero weights) must return the start, not
    0/0; an undamped H̄ with a direction in its null space must stop, not divide by zero."""
    jac = DenseJacobian(seed=7)
    zero_w, zero_x = (
        torch.zeros(2, jac.m, dtype=torch.float64),
        torch.zeros(12, dtype=torch.float64),
    )
    for iters in (0, 1, 3):
        out = gauss_newton_cg(
            jac.jvp, jac.vjp, zero_w, 1e-2, iters, x0=zero_x, image0=torch.zeros_like(zero_w)
        )
        assert out.iterations == 0 and not out.x.isnan().any() and not out.x.any(), iters
        assert out.residual == 0.0 and not out.image.any()
    # without damping, a direction whose image vanishes (rounding can make one) has p·H̄p = 0
    w = torch.randn(2, jac.m, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    out = gauss_newton_cg(lambda p: torch.zeros_like(w), jac.vjp, w, 0.0, 3)
    assert out.iterations == 0 and not out.x.any() and not out.image.any()


def test_gauss_newton_cg_refuses_a_start_without_its_image():
    jac = DenseJacobian()
    w = torch.zeros(2, jac.m, dtype=torch.float64)
    with pytest.raises(ValueError, match="together"):
        gauss_newton_cg(jac.jvp, jac.vjp, w, 1e-2, 1, x0=torch.zeros(12, dtype=torch.float64))
    with pytest.raises(ValueError, match="image0 must be"):
        gauss_newton_cg(
            jac.jvp,
            jac.vjp,
            w,
            1e-2,
            1,
            x0=torch.zeros(12, dtype=torch.float64),
            image0=torch.zeros(1, jac.m, dtype=torch.float64),
        )


def test_gauss_newton_recycler_gives_the_dense_galerkin_guess_from_images_alone():
    jac, eps, k = DenseJacobian(seed=5, dim=20), 1e-2, 6
    gen = torch.Generator().manual_seed(6)
    recycler = GaussNewtonRecycler(size=k, damping=eps)
    w = torch.randn(2, jac.m, generator=gen, dtype=torch.float64)
    assert recycler.initial_guess(w) is None
    basis = torch.randn(k + 2, 20, generator=gen, dtype=torch.float64)
    for p in basis:
        recycler.add(2.5 * p, 2.5 * torch.einsum("hmd,d->hm", jac.j, p))  # scale must not matter
    assert len(recycler) == k  # the oldest two left
    jac.calls.update(jvp=0, vjp=0)
    x0, image0 = recycler.initial_guess(w)
    assert jac.calls == {"jvp": 0, "vjp": 0}
    h, v = jac.h(eps), jac.v(w)
    p = basis[-k:].T  # (D, k): the H̄-norm-best point of the span, densely
    ref = p @ torch.linalg.solve(p.T @ h @ p, p.T @ v)
    assert torch.allclose(x0, ref, rtol=1e-8, atol=1e-10)
    assert torch.allclose(image0, torch.einsum("hmd,d->hm", jac.j, ref), rtol=1e-8, atol=1e-10)
    # the same guess as the parameter-space recycler given the pairs (p, H̄p)
    krylov = KrylovRecycler(size=k)
    for q in basis:
        krylov.add(q, h @ q)
    assert torch.allclose(krylov.initial_guess(v)[0], x0, rtol=1e-7, atol=1e-10)
    with pytest.raises(ValueError, match="weights must be"):
        recycler.initial_guess(w[:1])
    with pytest.raises(ValueError, match="image must be"):
        recycler.add(basis[0], w[:1])
