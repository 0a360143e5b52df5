"""The plain TRPO step used by the baselines (independent and centralized TRPO).

Natural gradient s = F⁻¹g by conjugate gradient, the step scaled to the KL boundary
½sᵀFs·α² = δ, then a backtracking line search on the exact surrogate and KL (Schulman et al.).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from agent_node.cg import conjugate_gradient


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
) -> TRPOStep:
    """One trust-region step maximising `surrogate` subject to mean KL ≤ max_kl.

    Args:
        theta_old: (D,); grad: (D,) ∇surrogate at θ_old; fvp: v ↦ Fv (D,) → (D,).
        surrogate: θ → estimated objective (to maximise); kl: θ → mean KL from θ_old.
        max_kl: δ; cg_iters, cg_tol: conjugate-gradient budget.
        shrink, max_backtracks: line search θ_old + shrink^k·step.
        kl_factor: accept a candidate with KL ≤ kl_factor·δ.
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
        fraction *= shrink
    return TRPOStep(theta_old, 0.0, 0.0, 0.0, solve.residual)
