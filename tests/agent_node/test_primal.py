"""The primal step for an H̄ that is or is not G, the copies of the non-acting heads, the
final KL line search and the link stopping rule, against dense references on tiny problems."""

from __future__ import annotations

import gc
import math
import weakref

import pytest
import torch
from torch.autograd.functional import hessian, jacobian

from agent_node.admm import LinkStop, kl_line_search, link_residual, solve_trust_region
from agent_node.fisher import kl_of_logits, make_fisher_vector_product, make_gauss_newton_product
from agent_node.learner import MatrpoLearner
from agent_node.linearised import LinearisedMLP, ScoreJacobian
from agent_node.policy import head_log_probs, head_logits
from run_contract.hyperparameters import UpdateConfig

from .conftest import N_HEADS, bisect_multiplier, tiny_problem

# ----------------------------------------------------------------- dense references


def dense_tr_solution(v, q, h, max_kl):
    """argmin −vᵀx + ½xᵀQx s.t. ½xᵀHx ≤ δ' by bisection on λ (Q + λH)x = v: (x, λ)."""
    return bisect_multiplier(lambda lam: torch.linalg.solve(q + lam * h, v), h, max_kl)


def random_spd(d, seed, scale=1.0, floor=0.05):
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(d, d, generator=gen)
    return scale * a @ a.T / d + floor * torch.eye(d)


def low_rank_psd(d, rank, seed):
    gen = torch.Generator().manual_seed(seed)
    b = torch.randn(d, rank, generator=gen)
    return b @ b.T / rank


def solver(v, q, h):
    """The callables solve_trust_region takes, from dense Q = cG and H̄."""
    calls = []

    def solve(lam):
        calls.append(lam)
        return torch.linalg.solve(q + lam * h, v)

    return solve, (lambda x: float(0.5 * x @ h @ x)), calls


def scale(x, a):
    return a * x


# ----------------------------------------------------------------- solve_trust_region


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trust_region_matches_dense_solve_when_hbar_is_not_g(seed):
    d, c = 12, 3.0
    g = low_rank_psd(d, 5, seed) + 1e-3 * torch.eye(d)  # rank-deficient G, damped
    h = random_spd(d, seed + 100)  # H̄ ≠ G
    v = torch.randn(d, generator=torch.Generator().manual_seed(seed + 7))
    max_kl = 1e-3
    solve, model_kl, _ = solver(v, c * g, h)
    out = solve_trust_region(solve, model_kl, max_kl, c, 1e-9, 60, scale)
    x_ref, lam_ref = dense_tr_solution(v, c * g, h, max_kl)
    assert lam_ref > 0 and out.on_boundary
    assert out.multiplier == pytest.approx(lam_ref, rel=1e-5)
    assert torch.allclose(out.x, x_ref, rtol=1e-5, atol=1e-9)
    assert out.model_kl == pytest.approx(max_kl, rel=1e-8)


def test_trust_region_interior_when_the_penalty_dominates():
    d, c = 10, 50.0
    g = random_spd(d, 3)
    h = random_spd(d, 4)
    v = torch.randn(d, generator=torch.Generator().manual_seed(5)) * 0.01
    solve, model_kl, calls = solver(v, c * g, h)
    out = solve_trust_region(solve, model_kl, 1.0, c, 0.05, 8, scale)
    x_ref, lam_ref = dense_tr_solution(v, c * g, h, 1.0)
    assert lam_ref == 0.0 and out.multiplier == 0.0 and not out.on_boundary
    assert calls == [0.0] and torch.allclose(out.x, x_ref)


def test_trust_region_first_secant_step_is_exact_when_hbar_equals_g():
    """φ(λ) = φ(0)c²/(λ + c)² when H̄ = G: the search needs the solve at 0 and one more."""
    d, c = 10, 2.0
    g = random_spd(d, 6)
    v = torch.randn(d, generator=torch.Generator().manual_seed(8))
    solve, model_kl, calls = solver(v, c * g, g)
    out = solve_trust_region(solve, model_kl, 1e-4, c, 1e-9, 8, scale)
    assert out.solves == 2 and len(calls) == 2
    x_ref, lam_ref = dense_tr_solution(v, c * g, g, 1e-4)
    assert torch.allclose(out.x, x_ref, rtol=1e-6, atol=1e-10)


def test_trust_region_never_leaves_the_region_when_out_of_solves():
    d, c = 12, 0.5
    g = low_rank_psd(d, 3, 9) + 1e-4 * torch.eye(d)
    h = random_spd(d, 10, scale=5.0)
    v = torch.randn(d, generator=torch.Generator().manual_seed(11))
    solve, model_kl, _ = solver(v, c * g, h)
    out = solve_trust_region(solve, model_kl, 1e-5, c, 1e-12, 2, scale)
    assert model_kl(out.x) <= 1e-5 * (1 + 1e-9)
    assert out.on_boundary and out.solves == 2


def test_trust_region_validates_arguments():
    with pytest.raises(ValueError, match="max_solves"):
        solve_trust_region(lambda lam: 0, lambda x: 0.0, 1e-3, 1.0, 0.1, 1, scale)


# ----------------------------------------------------------------- products


def dense_jacobian(policy, theta, obs, actions):
    """(N, M, D) Jacobian of every head's log-probability of the sampled action."""
    return jacobian(lambda th: head_log_probs(policy, th, obs, actions), theta)


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize("heads", [None, [1]])
def test_gauss_newton_product_is_jtj_over_m(closed_form, heads):
    policy, theta, obs, actions = tiny_problem(3)
    jac = dense_jacobian(policy, theta, obs, actions)
    used = jac if heads is None else jac[heads]
    g = torch.einsum("nmd,nme->de", used, used) / obs.shape[0] + 0.01 * torch.eye(theta.numel())
    gvp = make_gauss_newton_product(policy, theta, obs, actions, 0.01, closed_form, heads)
    v = torch.randn(theta.numel(), generator=torch.Generator().manual_seed(1))
    assert torch.allclose(gvp(v), g @ v, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("closed_form", [True, False])
def test_fisher_of_one_head_is_the_hessian_of_its_kl(closed_form):
    policy, theta, obs, _ = tiny_problem(4)
    with torch.no_grad():
        old = head_logits(policy, theta, obs)

    def kl_head(th):
        return kl_of_logits(old[:, 2:3], head_logits(policy, th, obs)[:, 2:3])

    f = hessian(kl_head, theta)
    fvp = make_fisher_vector_product(policy, theta, obs, 0.0, 1, closed_form, heads=[2])
    v = torch.randn(theta.numel(), generator=torch.Generator().manual_seed(2))
    assert torch.allclose(fvp(v), f @ v, rtol=1e-7, atol=1e-10)
    with pytest.raises(ValueError, match="subset"):
        make_fisher_vector_product(policy, theta, obs, 0.0, heads=[N_HEADS])


# ----------------------------------------------------------------- the learner's step


def learner_with_state(cfg, seed=0, links=((0, 1), (0, 2))):
    """Agent 0 of a triangle with random duals and estimators, so V has every term."""
    policy, theta, obs, actions = tiny_problem(seed, n_samples=20)
    gen = torch.Generator().manual_seed(seed + 50)
    adv = torch.randn(obs.shape[0], generator=gen)
    learner = MatrpoLearner(0, policy, theta, obs, actions, adv, list(links), cfg)
    learner.y = torch.randn_like(learner.y, generator=gen) * 0.3
    learner.z = torch.randn_like(learner.z, generator=gen) * 0.05
    return learner


def dense_problem(learner, cfg):
    """V, Q = c·(penalty curvature), H̄ of problem (28) for the learner, built from dense
    Jacobians: over x (D,) for network heads, over [x, u] with copies. The penalty's
    curvature is G = (1/M) Σ JⁿᵀJⁿ + ε_GN·I ('gauss_newton', 'exact'), or the damped Fisher
    itself ('fisher', the closed form's model)."""
    policy, theta, obs, actions = learner.policy, learner.theta_old, learner.obs, learner.actions
    m, c, q = obs.shape[0], len(learner.links) * cfg.beta, learner.agent
    jac = dense_jacobian(policy, theta, obs, actions)
    signs = learner.signs.view(-1, 1, 1)
    w = learner.adv - (signs * learner.y).sum(0) + cfg.beta * (signs * learner.z).sum(0)
    heads = [q] if cfg.other_heads == "copies" else list(range(N_HEADS))
    jn = jac[heads]
    d = theta.numel()
    v = torch.einsum("nmd,nm->d", jn, w[heads]) / m
    g = torch.einsum("nmd,nme->de", jn, jn) / m + cfg.gn_damping * torch.eye(d)
    if cfg.primal == "gauss_newton":
        h = g
    else:
        with torch.no_grad():
            old = head_logits(policy, theta, obs)

        def kl(th):
            return kl_of_logits(old[:, heads], head_logits(policy, th, obs)[:, heads])

        h = hessian(kl, theta) + cfg.cg_damping * torch.eye(d)
        if cfg.primal == "fisher":  # H̄ = F + damping·I is the penalty's curvature too (eq. 33)
            g = h
    if cfg.other_heads == "copies":
        others = [n for n in range(N_HEADS) if n != q]
        k = len(others) * m
        v = torch.cat([v, w[others].reshape(-1) / m])
        g = torch.block_diag(g, torch.eye(k) / m)
        h = torch.block_diag(h, torch.zeros(k, k))  # the copies are not in the trust region
    return v, c * g, h


@pytest.mark.parametrize("primal", ["gauss_newton", "exact", "fisher"])
@pytest.mark.parametrize("other_heads", ["network", "copies"])
@pytest.mark.parametrize("max_kl", [1e-3, 10.0])
def test_learner_primal_step_solves_problem_28(primal, other_heads, max_kl):
    cfg = UpdateConfig(
        max_kl=max_kl,
        beta=0.7,
        primal=primal,
        other_heads=other_heads,
        guard=False,
        primal_cg_iters=400,
        cg_iters=400,  # the 'exact' step's inner solves
        cg_tol=1e-13,
        cg_damping=0.05,
        gn_damping=0.02,
        fisher_stride=1,
        tr_search_tol=1e-7,
        tr_search_evals=60,
    )
    learner = learner_with_state(cfg, seed=1)
    v, q, h = dense_problem(learner, cfg)
    x_ref, lam_ref = dense_tr_solution(v, q, h, max_kl)
    learner.step([(0, 1)])
    d = learner.theta.numel()
    x = learner.theta - learner.theta_old
    assert (lam_ref > 0) == (max_kl < 1.0)  # both cases are exercised
    assert torch.allclose(x, x_ref[:d], rtol=1e-4, atol=1e-8), float((x - x_ref[:d]).norm())
    if other_heads == "copies":
        others = [n for n in range(N_HEADS) if n != 0]
        u = learner.u[others].reshape(-1)
        assert torch.allclose(u, x_ref[d:], rtol=1e-4, atol=1e-8)
        assert torch.equal(learner.u[0], torch.zeros_like(learner.u[0]))
    else:
        assert torch.equal(learner.u, torch.zeros_like(learner.u))


def test_copies_send_the_network_row_and_the_copies():
    cfg = UpdateConfig(
        other_heads="copies",
        guard=False,
        primal="gauss_newton",
        max_kl=0.01,
        link_values="exact",  # the network row is the exact log-ratio
    )
    learner = learner_with_state(cfg, seed=2)
    r = learner.step([(0, 1), (0, 2)])
    exact = head_log_probs(learner.policy, learner.theta, learner.obs, learner.actions)
    own = exact[0] - learner.logp_old[0]
    for edge, sign in (((0, 1), 1.0), ((0, 2), 1.0)):  # agent 0 is the low end of both
        assert torch.allclose(r[edge][0], sign * own)
        assert torch.equal(r[edge][1:], sign * learner.u[1:])
    # the KL it reports is the acting head's: the network's other heads are never used
    with torch.no_grad():
        old = head_logits(learner.policy, learner.theta_old, learner.obs)
        new = head_logits(learner.policy, learner.theta, learner.obs)
    assert learner.kl(learner.theta) == pytest.approx(float(kl_of_logits(old[:, :1], new[:, :1])))


def test_guard_is_refused_with_copies():
    with pytest.raises(ValueError, match="guard"):
        UpdateConfig(other_heads="copies", guard=True)


def test_final_line_search_brings_the_exact_kl_inside():
    cfg = UpdateConfig(
        guard=False,
        primal="gauss_newton",
        gn_damping=1e-4,
        max_kl=1e-3,
        final_line_search=True,
        primal_cg_iters=10,  # a solve close enough to the model step to overshoot the KL
    )
    learner = learner_with_state(cfg, seed=3)
    learner.step([(0, 1)])
    before = learner.kl(learner.theta)
    assert before > cfg.max_kl  # the exact KL of the model step overshoots here
    direction = learner.theta - learner.theta_old
    theta = learner.finalize()
    assert learner.kl(theta) <= cfg.max_kl and 0 < learner.final_fraction < 1
    assert torch.allclose(theta - learner.theta_old, learner.final_fraction * direction)


def test_kl_line_search_keeps_theta_old_when_nothing_fits():
    theta_old, x = torch.zeros(3), torch.ones(3)
    theta, fraction, kl = kl_line_search(theta_old, x, lambda t: 1.0 + float(t.sum()), 0.5, 0.5, 4)
    assert fraction == 0.0 and torch.equal(theta, theta_old) and kl == 0.0
    # a quadratic KL: the second try (the α² estimate) lands just inside
    theta, fraction, kl = kl_line_search(theta_old, x, lambda t: float(t @ t), 0.5, 0.5, 4)
    assert fraction == pytest.approx(0.98 * math.sqrt(0.5 / 3)) and kl < 0.5
    assert kl == pytest.approx(0.98**2 * 0.5)
    # a KL that grows slower than α²: the estimate is still outside, then α halves
    theta, fraction, kl = kl_line_search(theta_old, x, lambda t: float(t.sum()), 0.5, 0.5, 4)
    first = 0.98 * math.sqrt(0.5 / 3)
    assert fraction == pytest.approx(first / 4) and kl == pytest.approx(3 * first / 4)
    assert torch.allclose(theta, fraction * x)


# ----------------------------------------------------------------- residual and stopping


def test_link_residual_is_symmetric_bit_for_bit():
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(3, 1000, generator=gen, dtype=torch.float32)
    b = -a + 0.1 * torch.randn(3, 1000, generator=gen, dtype=torch.float32)
    assert link_residual(a, b) == link_residual(b, a)
    ref = float((a + b).norm() / math.sqrt(0.5 * (float(a.norm()) ** 2 + float(b.norm()) ** 2)))
    assert link_residual(a, b) == pytest.approx(ref, rel=1e-5)
    assert link_residual(a, -a) == 0.0
    assert link_residual(torch.zeros(2, 2), torch.zeros(2, 2)) == 0.0


def test_link_stop_by_tolerance_and_by_patience():
    by_tol = LinkStop(tol=0.1, patience=0)
    assert [by_tol.update(r) for r in (0.5, 0.3, 0.09)] == [False, False, True]
    by_patience = LinkStop(tol=0.0, patience=2)
    assert [by_patience.update(r) for r in (0.5, 0.3, 0.31, 0.29, 0.4, 0.35)] == [
        False,
        False,
        False,
        False,
        False,
        True,
    ]
    never = LinkStop(tol=0.0, patience=0)
    assert not any(never.update(r) for r in (1.0, 1.0, 1.0, 0.0))


@pytest.mark.parametrize("cg_iters", [1, 3])
@pytest.mark.parametrize("other_heads", ["copies", "network"])
def test_linear_link_values_from_the_cg_products_equal_a_jacobian_product(cg_iters, other_heads):
    """With link_values = linear the sent Jx is the image that the Gauss-Newton solve carries
    (the recycled start's from the stored images, plus each direction's Jp): it must equal
    J(θ − θ_old) by a product of its own, round after round (recycled guesses, several CG
    directions)."""
    cfg = UpdateConfig(
        primal="gauss_newton",
        other_heads=other_heads,
        guard=False,
        link_values="linear",
        primal_cg_iters=cg_iters,
        cg_recycle=6,
        cg_tol=1e-12,
    )
    learner = learner_with_state(cfg, seed=4)
    tracked = 0
    for k in range(6):
        sent = learner.step([(0, 1), (0, 2)])
        tracked += learner._step_image is not None
        x = learner.theta - learner.theta_old
        with torch.no_grad():
            direct = ScoreJacobian(
                LinearisedMLP(learner.policy, learner.theta_old, learner.obs), learner.actions
            ).jvp(x)
        heads = [0] if other_heads == "copies" else list(range(N_HEADS))
        assert torch.allclose(sent[(0, 1)][heads], direct[heads], rtol=1e-6, atol=1e-9), k
        for edge in ((0, 1), (0, 2)):
            learner.complete(edge, -0.8 * sent[edge])
    assert tracked >= 5  # the images were used (the first step may start from nothing)


@pytest.mark.parametrize("primal", ["gauss_newton", "fisher", "exact"])
@pytest.mark.parametrize("closed_form", [True, False])
def test_a_finished_learner_is_freed_without_the_cycle_collector(primal, closed_form):
    """Every policy iteration builds new learners holding the iteration's per-layer scores
    (|heads|·M·widths floats). A reference cycle through the learner (e.g. a product closure
    holding a bound method of it) would leave each iteration's tensors to the cycle collector,
    which runs on object counts, not bytes: a training worker grew from 0.6 to 2.2 GB over 30
    paper-size iterations that way. Reference counting alone must free a learner."""
    cfg = UpdateConfig(primal=primal, closed_form_jacobians=closed_form, cg_recycle=4)

    def used_learner() -> MatrpoLearner:
        learner = learner_with_state(cfg, seed=6)
        for _ in range(2):
            sent = learner.step([(0, 1), (0, 2)])
            for edge in ((0, 1), (0, 2)):
                learner.complete(edge, -0.5 * sent[edge])
        learner.finalize()
        return learner

    # a first learner: torch.func imports a module lazily on its first use, and the frames
    # of that one-time import hold the caller's locals until the collector runs
    used_learner()
    gc.collect()
    gc.disable()
    try:
        alive = weakref.ref(used_learner())
        assert alive() is None
    finally:
        gc.enable()


@pytest.mark.parametrize("other_heads", ["copies", "network"])
@pytest.mark.parametrize("cg_recycle", [0, 40])
def test_zero_advantages_leave_theta_at_theta_old_without_nan(other_heads, cg_recycle):
    """All-zero advantages and duals make V = 0 in every round: the step must be zero, and
    the second round's warm start (the zero solution) must not divide 0 by 0."""
    cfg = UpdateConfig(other_heads=other_heads, cg_recycle=cg_recycle)
    policy, theta, obs, actions = tiny_problem(3, n_samples=20)
    adv = torch.zeros(obs.shape[0])
    learner = MatrpoLearner(0, policy, theta, obs, actions, adv, [(0, 1), (0, 2)], cfg)
    for _ in range(3):
        sent = learner.step([(0, 1), (0, 2)])
        for edge, r in sent.items():
            assert torch.isfinite(r).all() and not r.any(), edge
            learner.complete(edge, torch.zeros_like(r))
        assert torch.equal(learner.theta, learner.theta_old)
    assert torch.equal(learner.finalize(), learner.theta_old)
