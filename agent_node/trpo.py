"""The plain TRPO step used by the baselines (independent and centralized TRPO).

Natural gradient s = F⁻¹g by conjugate gradient, the step scaled to the KL boundary
½sᵀFs·α² = δ, then a backtracking line search on the exact surrogate and KL (Schulman et al.),
shared with MATRPO's final line search (`next_fraction`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from agent_node.cg import conjugate_gradient

KL_ESTIMATE_MARGIN = 0.98
"""the quadratic estimate of the step fraction (`next_fraction`) aims this much inside the
bound, since the KL is only second order in the fraction."""


def next_fraction(
    fraction: float, candidate_kl: float, max_kl: float, shrink: float, kl_estimate: bool
) -> float:
    """The step fraction a backtracking line search tries after `fraction` failed.

    With `kl_estimate`, a full step (fraction 1) whose KL is above `max_kl` is followed by the
    quadratic estimate KL_ESTIMATE_MARGIN·sqrt(max_kl/candidate_kl) (the KL grows as α² near
    θ_old); otherwise, and after that, the fraction shrinks by `shrink` (Schulman et al.)."""
    if kl_estimate and fraction == 1.0 and candidate_kl > max_kl:
        return KL_ESTIMATE_MARGIN * math.sqrt(max_kl / candidate_kl)
    return fraction * shrink


@dataclass(frozen=True)
class TrustRegionProblem:
    """One policy's TRPO problem at θ_old (eq. 9 of the paper, for one learner): what
    `trpo_step` needs, with the surrogate kept as its parts so that problems compose
    (`joint_problem`)."""

    theta: Tensor
    """(D,) θ_old."""
    grad: Tensor
    """(D,) ∇surrogate at θ_old."""
    fvp: Callable[[Tensor], Tensor]
    """v ↦ Fv, (D,) → (D,) (damped)."""
    log_ratio: Callable[[Tensor], Tensor]
    """θ ↦ (M,) log π(a_m|o_m; θ) − log π_old(a_m|o_m), summed over the policy's heads."""
    adv: Tensor
    """(M,) the advantages the surrogate weighs the ratios by."""
    kl: Callable[[Tensor], float]
    """θ ↦ mean KL of π(·; θ) from π_old."""

    def surrogate(self, theta: Tensor) -> float:
        """(1/M) Σ_m exp(log_ratio(θ))_m · adv_m."""
        return float((self.log_ratio(theta).exp() * self.adv).mean())


def joint_problem(problems: Sequence[TrustRegionProblem]) -> TrustRegionProblem:
    """The problems of independent policies π_q (disjoint parameters, the same samples and
    advantages) as one problem of their product π = Π_q π_q: θ = (θ_1, …, θ_N).

    The product's log-ratio is Σ_q log_ratio_q, its KL Σ_q KL_q (the KL of a product of
    independent factors), its Fisher block diagonal, and its surrogate's gradient at θ_old
    the stacked gradients (each factor's ratio is 1 there). One `trpo_step` on it bounds the
    sum of the KLs by δ with one step size and one line search for all, where N separate
    steps bound each KL by δ.

    Args:
        problems: N ≥ 1 problems whose `adv` are equal (M,); thetas (D_q,).
    Returns:
        the problem over (Σ_q D_q,).
    """
    if not problems:
        raise ValueError("joint_problem needs at least one problem")
    adv = problems[0].adv
    if any(not torch.equal(p.adv, adv) for p in problems[1:]):
        raise ValueError("the problems of a product policy weigh its ratios by one advantage")
    sizes = [p.theta.numel() for p in problems]

    def parts(x: Tensor) -> tuple[Tensor, ...]:
        return torch.split(x, sizes)

    def fvp(v: Tensor) -> Tensor:
        return torch.cat([p.fvp(x) for p, x in zip(problems, parts(v), strict=True)])

    def log_ratio(theta: Tensor) -> Tensor:
        terms = [p.log_ratio(x) for p, x in zip(problems, parts(theta), strict=True)]
        return torch.stack(terms).sum(0)

    def kl(theta: Tensor) -> float:
        return sum(p.kl(x) for p, x in zip(problems, parts(theta), strict=True))

    return TrustRegionProblem(
        theta=torch.cat([p.theta for p in problems]),
        grad=torch.cat([p.grad for p in problems]),
        fvp=fvp,
        log_ratio=log_ratio,
        adv=adv,
        kl=kl,
    )


@dataclass(frozen=True)
class TRPOStep:
    """Result of one TRPO update."""

    theta: Tensor
    """(D,) new parameters (θ_old if the line search failed)."""
    kl: float
    """exact mean KL of the new policy from the old."""
    improvement: float
    """surrogate(θ) − surrogate(θ_old)."""
    fraction: float
    """fraction of the full step taken; 0 when no step was accepted."""
    cg_residual: float
    """relative residual of the natural-gradient solve."""


def trpo_step(
    theta_old: Tensor,
    grad: Tensor,
    fvp: Callable[[Tensor], Tensor],
    surrogate: Callable[[Tensor], float],
    kl: Callable[[Tensor], float],
    max_kl: float,
    cg_iters: int,
    cg_tol: float,
    shrink: float,
    max_backtracks: int,
    kl_factor: float = 1.0,
    kl_estimate: bool = False,
) -> TRPOStep:
    """One trust-region step maximising `surrogate` subject to mean KL ≤ max_kl.

    Args:
        theta_old: (D,); grad: (D,) ∇surrogate at θ_old; fvp: v ↦ Fv (D,) → (D,).
        surrogate: θ → estimated objective (to maximise); kl: θ → mean KL from θ_old.
        max_kl: δ; cg_iters, cg_tol: conjugate-gradient budget.
        shrink, max_backtracks: line search θ_old + shrink^k·step.
        kl_factor: accept a candidate with KL ≤ kl_factor·δ.
        kl_estimate: after a full step outside the KL bound, try the quadratic estimate of the
            fraction before shrinking (`next_fraction`); False: shrink only.
    """
    solve = conjugate_gradient(fvp, grad, cg_iters, cg_tol)
    s = solve.x
    shs = float(torch.dot(s, fvp(s)))
    if not math.isfinite(shs) or shs <= 0:
        return TRPOStep(theta_old, 0.0, 0.0, 0.0, solve.residual)
    full_step = s * math.sqrt(2.0 * max_kl / shs)
    base = surrogate(theta_old)
    fraction = 1.0
    for _ in range(max_backtracks):
        candidate = theta_old + fraction * full_step
        improvement = surrogate(candidate) - base
        candidate_kl = kl(candidate)
        if candidate_kl <= kl_factor * max_kl and improvement > 0:
            return TRPOStep(candidate, candidate_kl, improvement, fraction, solve.residual)
        fraction = next_fraction(fraction, candidate_kl, kl_factor * max_kl, shrink, kl_estimate)
    return TRPOStep(theta_old, 0.0, 0.0, 0.0, solve.residual)
