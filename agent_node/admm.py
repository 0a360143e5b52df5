"""The asynchronous-ADMM consensus step of MATRPO in closed form (paper eq. 19, Appendix B).

Notation for agent q: x = θ^q − θ^q_old; its incident links e ∈ E(q) with incidence signs C_e^q
(±1); per link and head n the estimator z_e^{qn} ∈ R^M and dual y_e^{qn} ∈ R^M, stacked here
as tensors of shape (L, N, M) for the L = |E(q)| incident links, in a fixed link order.
Nothing in this module knows about the bus: messages are just tensors (`link_ratio_bound`,
`implausible_link_ratios`: what a received r may be).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from agent_node.trpo import next_fraction
from run_contract.hyperparameters import UpdateConfig


def admm_weights(adv: Tensor, y: Tensor, z: Tensor, signs: Tensor, beta: float) -> Tensor:
    """wⁿ = Â − Σ_e C_e y_eⁿ + β Σ_e C_e z_eⁿ, the per-head weights inside V (eq. 19).

    Args:
        adv: (M,) the agent's advantages Â^q.
        y, z: (L, N, M) duals and estimators of the incident links.
        signs: (L,) incidence signs C_e^q.
        beta: ADMM penalty β.
    Returns:
        (N, M) weights; V = (1/M) Σₙ Jⁿᵀwⁿ.
    """
    c = signs.to(y.dtype).view(-1, 1, 1)
    return adv.unsqueeze(0) - (c * y).sum(0) + beta * (c * z).sum(0)


@dataclass(frozen=True)
class PrimalStep:
    """x = θ^q − θ^q_old from the closed-form primal update."""

    x: Tensor
    """(D,) the step."""
    scale: float
    """x = s / scale."""
    multiplier: float
    """λ ≥ 0 of the trust-region constraint; 0 when the constraint is inactive."""
    on_boundary: bool
    """True when ½xᵀH̄x = δ/N (λ > 0)."""


def admm_primal_step(vs: float, s: Tensor, n_links: int, beta: float, max_kl: float) -> PrimalStep:
    """argmin of the linearised augmented Lagrangian (18) over ½xᵀH̄x ≤ δ/N (problem 28).

    With H̄ ≈ (1/M) Σₙ JⁿᵀJⁿ the minimiser is x = s / (λ + |E(q)|β) with s = H̄⁻¹V (eq. 33).
    The paper's closed form (eqs. 36–37) sets λ = sqrt(Vᵀs / (2δ/N)) − |E(q)|β, which is valid
    only when that is ≥ 0; otherwise the constraint is inactive (λ = 0) and the minimiser
    s / (|E(q)|β) lies strictly inside the trust region. Hence
    x = s / max(|E(q)|β, sqrt(Vᵀs / (2δ/N))).

    Args:
        vs: Vᵀs, V of eq. (19) (`gauss_newton_cg` gives it as w·(Js)/M without V).
        s: (D,) H̄⁻¹V (from conjugate gradient).
        n_links: |E(q)| ≥ 1.
        beta: penalty β > 0.
        max_kl: δ/N > 0.
    """
    if n_links < 1 or beta <= 0 or max_kl <= 0:
        raise ValueError(
            f"need n_links >= 1, beta > 0, max_kl > 0; got {n_links}, {beta}, {max_kl}"
        )
    boundary_scale = math.sqrt(max(vs, 0.0) / (2.0 * max_kl))
    penalty_scale = n_links * beta
    scale = max(penalty_scale, boundary_scale)
    return PrimalStep(
        s / scale,
        scale,
        boundary_scale - penalty_scale if scale > penalty_scale else 0.0,
        scale > penalty_scale,
    )


def link_update(y: Tensor, r_own: Tensor, r_other: Tensor, beta: float) -> tuple[Tensor, Tensor]:
    """The estimator and dual updates of link e at one endpoint (eq. 19).

    ν = ½(y^i + y^j) + ½β(r_own + r_other);  z_own = (y_own − ν)/β + r_own;  y ← ν,
    where r = C_e^q log Υ(θ^q) (N, M) is the endpoint's signed log-ratio after its primal step.
    Both endpoints start from the same y and apply the same update, so they always hold the
    same y and it never travels: with y^i = y^j = y this is ν = y + ½β(r_own + r_other) and
    z_own = ½(r_own − r_other), which is antisymmetric (z^i + z^j = 0) and symmetric in ν in
    floating point too, so both ends keep the same y bit for bit.

    Args:
        y: (N, M) the link's dual, as both endpoints hold it.
        r_own, r_other: (N, M) signed log-ratios of the two endpoints.
        beta: penalty β.
    Returns:
        (z_own, y_new), each (N, M).
    """
    nu = y + (0.5 * beta) * (r_own + r_other)
    z_own = 0.5 * (r_own - r_other)
    return z_own, nu


@dataclass(frozen=True)
class TrustRegionSolution:
    """The minimiser of problem (28) for an H̄ that need not equal G."""

    x: object
    """the step, as the caller's `solve` returns it (a tensor, or a tuple of blocks)."""
    multiplier: float
    """λ ≥ 0 of the trust-region constraint."""
    on_boundary: bool
    """True when the constraint is active (λ > 0)."""
    model_kl: float
    """½xᵀH̄x of the returned x."""
    solves: int
    """linear solves spent."""


BRACKET_MARGIN = 0.01
"""`solve_trust_region`'s secant step stays this share of the bracket's width away from either
end, so that every step shrinks the bracket (plain regula falsi can stall at one end)."""


def solve_trust_region(
    solve: Callable[[float], object],
    model_kl: Callable[[object], float],
    max_kl: float,
    penalty: float,
    tol: float,
    max_solves: int,
    scale: Callable[[object, float], object],
) -> TrustRegionSolution:
    """argmin −Vᵀx + (c/2) xᵀGx subject to ½xᵀH̄x ≤ δ' (problem 28 with H̄ ≠ G), c = |E(q)|β.

    The KKT conditions give (λH̄ + cG) x(λ) = V with λ ≥ 0 and λ(½xᵀH̄x − δ') = 0. If the
    unconstrained minimiser x(0) is inside the trust region it is the answer; otherwise
    φ(λ) = ½x(λ)ᵀH̄x(λ) decreases in λ and λ solves φ(λ) = δ'. The search runs on
    ψ(λ) = φ(λ)^(−1/2), which is affine in λ when H̄ = G (φ(λ) = φ(0)c²/(λ + c)²; then the
    first secant step is exact), by secant steps kept inside a bracket (regula falsi). The
    returned x is scaled by sqrt(δ'/φ) onto the boundary when the search stops with φ > δ',
    so it never leaves the trust region.

    Args:
        solve: λ → x(λ), the solution of (λH̄ + cG)x = V (the caller warm-starts it).
        model_kl: x → ½xᵀH̄x.
        max_kl: δ' = δ/N > 0. penalty: c > 0. tol: accept |φ/δ' − 1| ≤ tol.
        max_solves: at most this many calls of `solve` (≥ 2).
        scale: (x, α) → αx for the caller's representation of x.
    """
    if max_kl <= 0 or penalty <= 0 or not 0 < tol < 1 or max_solves < 2:
        raise ValueError(
            f"need max_kl > 0, penalty > 0, 0 < tol < 1, max_solves >= 2; got "
            f"{max_kl}, {penalty}, {tol}, {max_solves}"
        )
    x = solve(0.0)
    kl = model_kl(x)
    solves = 1
    if kl <= max_kl * (1.0 + tol):
        return TrustRegionSolution(x, 0.0, False, kl, solves)
    target = 1.0 / math.sqrt(max_kl)
    lo, psi_lo = 0.0, 1.0 / math.sqrt(kl)
    hi, psi_hi, x_hi, kl_hi = math.inf, math.inf, None, 0.0
    lam = penalty * (math.sqrt(kl / max_kl) - 1.0)  # exact when H̄ = G
    while solves < max_solves:
        x = solve(lam)
        kl = model_kl(x)
        solves += 1
        if abs(kl / max_kl - 1.0) <= tol:
            return TrustRegionSolution(x, lam, True, kl, solves)
        psi = 1.0 / math.sqrt(kl) if kl > 0 else math.inf
        if kl > max_kl:
            lo, psi_lo = lam, psi
        else:
            hi, psi_hi, x_hi, kl_hi = lam, psi, x, kl
        if math.isinf(hi):
            # no feasible point yet: the H̄ = G model φ ∝ (λ + c)⁻² through this point
            lam = max((lam + penalty) * math.sqrt(kl / max_kl) - penalty, 2.0 * lo + penalty)
        else:
            lam = lo + (hi - lo) * (target - psi_lo) / (psi_hi - psi_lo)
            width = hi - lo
            lam = min(max(lam, lo + BRACKET_MARGIN * width), hi - BRACKET_MARGIN * width)
    if x_hi is not None:
        return TrustRegionSolution(x_hi, hi, True, kl_hi, solves)
    alpha = math.sqrt(max_kl / kl)
    return TrustRegionSolution(scale(x, alpha), lo, True, max_kl, solves)


def link_residual(r_a: Tensor, r_b: Tensor) -> float:
    """‖rᵃ + rᵇ‖ / sqrt((‖rᵃ‖² + ‖rᵇ‖²)/2): the disagreement on a link, symmetric in its ends.

    Both endpoints hold the same two float32 arrays (one sent, one received), and every
    operation here is symmetric in them, so both compute the same value bit for bit: the
    stopping rule (`LinkStop`) needs no message of its own. 0 at consensus (rᵃ = −rᵇ).
    """
    num = float(torch.linalg.vector_norm(r_a + r_b))
    sq_a = float(torch.dot(r_a.reshape(-1), r_a.reshape(-1)))
    sq_b = float(torch.dot(r_b.reshape(-1), r_b.reshape(-1)))
    denom = math.sqrt(0.5 * (sq_a + sq_b))
    return num / denom if denom > 0 else (0.0 if num == 0 else math.inf)


@dataclass
class LinkStop:
    """When a link's ADMM has converged or stalled (UpdateConfig.admm_tol, admm_patience).

    Fed the link's residual after each of its activations; both endpoints see the same
    residuals (`link_residual`), so they stop the link at the same activation.
    """

    tol: float
    """stop at residual ≤ tol (0: off)."""
    patience: int
    """stop after this many activations without a new minimum (0: off)."""
    best: float = math.inf
    since_best: int = 0
    stopped: bool = False

    def update(self, residual: float) -> bool:
        """Record a residual; True when the link stops now."""
        if residual < self.best:
            self.best, self.since_best = residual, 0
        else:
            self.since_best += 1
        if (self.tol > 0 and residual <= self.tol) or (
            self.patience > 0 and self.since_best >= self.patience
        ):
            self.stopped = True
        return self.stopped


def kl_line_search(
    theta_old: Tensor,
    x: Tensor,
    kl: Callable[[Tensor], float],
    max_kl: float,
    shrink: float,
    max_backtracks: int,
) -> tuple[Tensor, float, float]:
    """θ = θ_old + α·x for the largest tried α with kl(θ) ≤ max_kl (TRPO's line search on the
    KL alone: the team objective is not known to any one agent); θ_old when none passes.

    The full step is tried first; if its KL is above max_kl, the next α is the quadratic
    estimate sqrt(max_kl/kl) (the KL grows as α² near θ_old; × KL_ESTIMATE_MARGIN so that
    the estimate lands inside), then α shrinks by `shrink` per try (`trpo.next_fraction`).

    Returns:
        (θ, α, kl(θ)).
    """
    fraction = 1.0
    for _ in range(max_backtracks):
        candidate = theta_old + fraction * x
        candidate_kl = kl(candidate)
        if candidate_kl <= max_kl:
            return candidate, fraction, candidate_kl
        fraction = next_fraction(fraction, candidate_kl, max_kl, shrink, kl_estimate=True)
    return theta_old.clone(), 0.0, 0.0


def local_lagrangian(
    adv: Tensor, lr: Tensor, y: Tensor, z: Tensor, signs: Tensor, beta: float
) -> float:
    """Agent q's share of the augmented Lagrangian (18), for given log-ratios.

    (1/M)[−Σₙ Âᵀlrⁿ + Σ_e Σₙ y_eⁿᵀ(C_e lrⁿ − z_eⁿ) + (β/2)‖C_e lrⁿ − z_eⁿ‖²].
    With lr = Jx this is the model the closed form minimises; with exact log-ratios it is
    the merit the backtracking guard checks.

    Args:
        adv: (M,); lr: (N, M); y, z: (L, N, M); signs: (L,).
    """
    c = signs.to(lr.dtype).view(-1, 1, 1)
    gap = c * lr.unsqueeze(0) - z
    total = -(adv.unsqueeze(0) * lr).sum() + (y * gap).sum() + 0.5 * beta * (gap * gap).sum()
    return float(total) / adv.shape[0]


@dataclass(frozen=True)
class GuardResult:
    """Outcome of the backtracking guard."""

    theta: Tensor
    """(D,) the accepted parameters (the previous ones only when no try was inside the KL)."""
    fraction: float
    """the fraction of the move from θ_prev to the proposal taken (0: θ_prev was kept)."""
    kl: float
    """mean KL of the accepted θ from θ_old."""
    merit_ok: bool = True
    """False when no try improved the merit and the first try inside the KL was taken."""


def backtracking_guard(
    theta_old: Tensor,
    x: Tensor,
    theta_prev: Tensor,
    merit: Callable[[Tensor], float] | None,
    kl: Callable[[Tensor], float],
    max_kl: float,
    kl_factor: float,
    shrink: float,
    max_backtracks: int,
    keep_previous: bool = False,
) -> GuardResult:
    """Shrink the ADMM step until the exact KL and merit are acceptable (docs/algorithm.md).

    The proposal is θ* = θ_old + x. Tries θ = θ_prev + shrink^k · (θ* − θ_prev) for
    k = 0..max_backtracks−1 and accepts the first with kl(θ) ≤ kl_factor·max_kl and
    merit(θ) ≤ merit(theta_prev). If the merit rejects every try, the first try inside the KL
    is taken all the same: the duals y integrate the link residuals at every activation, so a
    primal held still by the merit check (measured by an outside audit of the ADMM step: 100 %
    of activations shrunk, θ fixed from activation 9 on) would let y integrate the residual of a
    θ that no longer moves. Only when no try is inside the KL is θ_prev kept. Backtracking runs
    from the agent's current θ, not from θ_old: the merit is compared with θ_prev's, and
    shrinking towards θ_old moves away from it once the duals have built up (measured: halving
    towards θ_old made the merit worse, not better, in most late activations).

    Args:
        theta_old: (D,) the trust region's centre; x: (D,) proposed step;
        theta_prev: (D,) the agent's parameters before this activation.
        merit: θ → local augmented Lagrangian with exact log-ratios; None checks the KL only.
        kl: θ → mean KL from θ_old.
        keep_previous: keep θ_prev whenever the merit rejects every try (the first default,
            `UpdateConfig.guard_keeps_previous`).
    """
    reference = merit(theta_prev) if merit is not None else 0.0
    move = theta_old + x - theta_prev
    fraction = 1.0
    inside: GuardResult | None = None
    for _ in range(max_backtracks):
        candidate = theta_prev + fraction * move
        candidate_kl = kl(candidate)
        if candidate_kl <= kl_factor * max_kl:
            if merit is None or merit(candidate) <= reference:
                return GuardResult(candidate, fraction, candidate_kl)
            if not keep_previous:
                inside = inside or GuardResult(candidate, fraction, candidate_kl, merit_ok=False)
        fraction *= shrink
    return inside or GuardResult(theta_prev, 0.0, kl(theta_prev))


LINK_SAFETY = 25.0
"""Safety factor of `link_ratio_bound` over its second-order estimate 2·KL (on Σr²/M; 5× on the
root mean square). Measured honest messages used at most 6.5 % of the bound with the guard on,
3 % without (docs/security.md)."""
UNGUARDED_KL_FACTOR = 40.0
"""With the guard off nothing caps the exact KL of a step: this allowance, as a multiple of δ/N,
takes guard_kl_factor's place in `link_kl_cap`. Measured (navigation N = 3): an unguarded step's
KL overshot δ/N by 1.5–4× with Fisher damping 1e-2 (docs/algorithm.md), by up to 71× with
damping 0, and Σr²/M grew to 52·δ/N over 25 unguarded iterations."""


def link_kl_cap(cfg: UpdateConfig) -> float:
    """The largest mean exact KL (from θ_old, summed over the N heads) of the θ whose log-ratios
    a neighbour sends: guard_kl_factor·δ/N when the guard is on (it accepts no θ beyond, and
    keeps the previous, accepted θ otherwise), else UNGUARDED_KL_FACTOR·δ/N (an allowance)."""
    return (cfg.guard_kl_factor if cfg.guard else UNGUARDED_KL_FACTOR) * cfg.max_kl


def link_ratio_bound(cfg: UpdateConfig) -> float:
    """Bound on Σₙ Σₘ (rⁿₘ)² / M of an honest neighbour's signed log-ratios r (N, M).

    r = C_e log Υ(θ^j) is the neighbour j's log-likelihood ratio of its factored policy at its
    new θ^j against θ^j_old, per head n and shared sample m (the sign C_e = ±1 drops out of r²).
    For one head and one observation, with p = π_old and p' = π_θ, the second-order expansion of
    KL(p ‖ p') in the log-ratio ρ = log p'/p is E_{a∼p}[ρ²]/2 (the first-order term
    E_p[ρ] = −KL is itself second order). Averaged over the M samples and summed over the heads,
    (1/M) Σₘ Σₙ (rⁿₘ)² ≈ 2·KL̄, where KL̄ is the mean KL the guard checks (`MatrpoLearner.kl`),
    so an honest message has Σr²/M ≈ 2·KL̄ ≤ 2·`link_kl_cap(cfg)`.

    The estimate is not exact: the sampled actions come from each agent's own head, not from
    the neighbour's model of it, the expansion holds for small steps only, and with
    link_values='linear' r is the linearisation Jx of the accepted step (eq. 17). Measured on
    navigation rollouts (N = 3, M = 200 to 2,000, up to 40 iterations) and treasure: Σr²/M
    reached 2.5·(2·KL̄); with the guard on (either link_values) at most 1.6·(2·link_kl_cap),
    i.e. 6.5 % of the bound; without it (damping 0.1, or 0) at most 3 %. With the guard off
    the bound rests on the UNGUARDED_KL_FACTOR allowance, not on a guarantee.

    The bound also caps every entry: |rⁿₘ| ≤ sqrt(M · bound). With the guard on, every θ an
    agent holds (θ_old, then each accepted θ) is inside the KL cap, so the bound holds at every
    activation whatever the history; unguarded, each step starts afresh from θ_old.
    """
    return LINK_SAFETY * 2.0 * link_kl_cap(cfg)


def copies_ratio_bound(cfg: UpdateConfig, n_agents: int) -> float:
    """Bound on Σ_{n≠j} Σₘ (rⁿₘ)² / M of the copies' rows of neighbour j's r (other_heads =
    'copies'; row j, its network head, is bounded by `link_ratio_bound`).

    The copies are uⁿ = wⁿ/c with c = |E(j)|β ≥ β. At the first activation wⁿ = Â^j, and the
    pooled advantage scale makes Σ_q mean(Â^q)² = N, so Σ_{n≠j} ‖uⁿ‖²/M ≤ (N − 1)·N/β²; at
    consensus uⁿ is agent n's own head, inside its trust region: (N − 1)·2·`link_kl_cap`. The
    bound is LINK_SAFETY times their sum. Measured on navigation N = 3 (jacobi, 30 rounds, 6
    iterations): the copies reached 1.0× the first term at β = 1, 1.9× at β = 3 and, with the
    Fisher primal, 20× at β = 10 (where the second term dominates): at most 8 % of the bound.
    With adv_scale 'none' or 'own' the first term does not hold (the caller passes inf).
    """
    others = n_agents - 1
    return LINK_SAFETY * (others * n_agents / cfg.beta**2 + others * 2.0 * link_kl_cap(cfg))


def implausible_link_ratios(
    r: np.ndarray | Tensor,
    bound: float,
    copies: tuple[int, float] | None = None,
) -> str | None:
    """None if the received r (N, M) satisfies Σr²/M ≤ `bound` (`link_ratio_bound`), else why
    not (computed in float64: no float32 input overflows). With copies = (j, copies_bound)
    (other_heads = 'copies', j the sender), row j is checked against `bound` and the other
    rows together against copies_bound (`copies_ratio_bound`)."""
    values = np.asarray(r, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] < 1:
        return f"r of shape {values.shape} is not (N, M)"
    if copies is None:
        return _mean_square_above(values, bound, "")
    row, copies_bound = copies
    if not 0 <= row < values.shape[0]:
        return f"sender row {row} outside r's {values.shape[0]} rows"
    others = np.delete(values, row, axis=0)
    return _mean_square_above(values[row : row + 1], bound, " (own head)") or (
        _mean_square_above(others, copies_bound, " (copies)") if others.size else None
    )


def _mean_square_above(values: np.ndarray, bound: float, what: str) -> str | None:
    mean_square = float(np.square(values).sum() / values.shape[1])
    if not math.isfinite(mean_square) or mean_square > bound:
        return (
            f"sum(r^2)/M{what} = {mean_square:.4g} exceeds the trust-region bound {bound:.4g} "
            f"(max |r| = {float(np.abs(values).max()):.4g})"
        )
    return None
