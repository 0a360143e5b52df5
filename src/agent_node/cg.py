"""Conjugate gradient for H s = b with H given only by products (H⁻¹g in TRPO, H̄⁻¹V in eq. 19)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class CGResult:
    """Solution and diagnostics of one conjugate-gradient solve."""

    x: Tensor
    """(D,) approximate solution."""
    iterations: int
    """matrix-vector products spent (excluding the warm start's residual)."""
    residual: float
    """‖b − Hx‖ / ‖b‖ at exit (0 when b = 0)."""


def conjugate_gradient(
    matvec: Callable[[Tensor], Tensor],
    b: Tensor,
    iters: int,
    tol: float = 1e-10,
    x0: Tensor | None = None,
) -> CGResult:
    """Solve H x = b for symmetric positive-definite H.

    Args:
        matvec: v (D,) → Hv (D,).
        b: (D,) right-hand side.
        iters: maximum number of iterations (products Hv).
        tol: stop when ‖r‖ ≤ tol·‖b‖.
        x0: optional warm start (D,), e.g. the previous solve's solution.
    Returns:
        CGResult with x, iterations and relative residual.
    """
    b_norm = torch.linalg.vector_norm(b).item()
    if b_norm == 0.0:
        return CGResult(torch.zeros_like(b), 0, 0.0)
    if x0 is None:
        x = torch.zeros_like(b)
        r = b.clone()
    else:
        x = x0.clone()
        r = b - matvec(x)
    p = r.clone()
    rr = torch.dot(r, r)
    threshold = (tol * b_norm) ** 2
    done = 0
    while done < iters and rr.item() > threshold:
        hp = matvec(p)
        alpha = rr / torch.dot(p, hp)
        x = x + alpha * p
        r = r - alpha * hp
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
        done += 1
    return CGResult(x, done, rr.sqrt().item() / b_norm)
