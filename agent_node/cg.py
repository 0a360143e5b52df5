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
    hx: Tensor
    """(D,) H x as CG's recursion tracks it (b − r), so that x can be reused without a product."""


def conjugate_gradient(
    matvec: Callable[[Tensor], Tensor],
    b: Tensor,
    iters: int,
    tol: float = 1e-10,
    x0: Tensor | None = None,
    hx0: Tensor | None = None,
    record: Callable[[Tensor, Tensor], None] | None = None,
) -> CGResult:
    """Solve H x = b for symmetric positive-definite H.

    Args:
        matvec: v (D,) → Hv (D,).
        b: (D,) right-hand side.
        iters: maximum number of iterations (products Hv).
        tol: stop when ‖r‖ ≤ tol·‖b‖.
        x0: optional warm start (D,), e.g. the previous solve's solution.
        hx0: H x0 when already known (e.g. from `KrylovRecycler.initial_guess`); saves the
            product that the warm start's residual would cost.
        record: called with every search direction p and its product Hp (for recycling).
    Returns:
        CGResult with x, iterations and relative residual.
    """
    b_norm = torch.linalg.vector_norm(b).item()
    if b_norm == 0.0:
        return CGResult(torch.zeros_like(b), 0, 0.0, torch.zeros_like(b))
    if x0 is None:
        x = torch.zeros_like(b)
        r = b.clone()
    else:
        x = x0.clone()
        r = b - (matvec(x) if hx0 is None else hx0)
    p = r.clone()
    rr = torch.dot(r, r)
    threshold = (tol * b_norm) ** 2
    done = 0
    while done < iters and rr.item() > threshold:
        hp = matvec(p)
        if record is not None:
            record(p, hp)
        alpha = rr / torch.dot(p, hp)
        x = x + alpha * p
        r = r - alpha * hp
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
        done += 1
    return CGResult(x, done, rr.sqrt().item() / b_norm, b - r)


class KrylovRecycler:
    """Galerkin initial guesses for a sequence of solves H xₖ = bₖ with one fixed H.

    Within one policy iteration every ADMM activation solves with the same H̄ (θ_old and the
    samples are fixed) and a right-hand side V that changes a little per activation. The
    recycler keeps the last `size` pairs (p, Hp) (CG's search directions and earlier solutions,
    each normalised) and proposes x₀ = P c with (PᵀHP) c = Pᵀb: the H-norm-best point of their
    span. It contains the previous solution, so x₀ is never worse (in the H-norm) than the
    plain warm start, and H x₀ = (HP) c comes without a product.
    """

    def __init__(self, size: int, rcond: float = 1e-8) -> None:
        if size < 1:
            raise ValueError(f"recycler size must be >= 1, got {size}")
        self.size, self.rcond = size, rcond
        # ring buffers of the pairs and their Gram matrix G[i, j] = p_i·Hp_j, kept up to
        # date one row per `add` so that a guess costs O(k·D), not the O(k²·D) of a new Gram
        self._p: Tensor | None = None
        self._hp: Tensor | None = None
        # optional linear images A p of the pairs (e.g. Jp, the log-ratio change), so that the
        # image of a guess P c is c @ images without a product; None once a pair came without
        self._img: Tensor | None = None
        self._img_ok = True
        self._last_c: Tensor | None = None
        self._gram = torch.zeros(size, size, dtype=torch.float64)
        self._count = 0
        self._next = 0

    def __len__(self) -> int:
        return self._count

    def add(self, p: Tensor, hp: Tensor, image: Tensor | None = None) -> None:
        """Remember a direction p (D,) and its product Hp (D,), with its image Ap (any shape,
        the same for every pair) when known; the oldest leaves when full."""
        norm = torch.linalg.vector_norm(p)
        if norm.item() == 0.0:
            return
        if self._p is None:
            self._p = p.new_zeros(self.size, p.numel())
            self._hp = p.new_zeros(self.size, p.numel())
        i = self._next
        self._p[i] = p / norm
        self._hp[i] = hp / norm
        if image is None:
            self._img_ok = False
        elif self._img_ok:
            if self._img is None:
                self._img = image.new_zeros(self.size, image.numel())
            self._img[i] = image.reshape(-1) / norm
        self._count = min(self._count + 1, self.size)
        self._next = (i + 1) % self.size
        n = self._count
        # H is symmetric: p_j·Hp_i = p_i·Hp_j; average the two float products
        col = 0.5 * (self._p[:n] @ self._hp[i] + self._hp[:n] @ self._p[i]).double()
        self._gram[:n, i] = col
        self._gram[i, :n] = col

    def initial_guess(self, b: Tensor) -> tuple[Tensor, Tensor] | None:
        """(x₀, H x₀) for H x = b from the remembered span, or None when it is empty."""
        if self._count == 0:
            return None
        n = self._count
        p, hp = self._p[:n], self._hp[:n]  # (k, D)
        evals, evecs = torch.linalg.eigh(self._gram[:n, :n])
        keep = evals > self.rcond * evals.max().clamp_min(0.0)
        if not bool(keep.any()):
            return None
        evals, evecs = evals[keep], evecs[:, keep]
        c = evecs @ ((evecs.T @ (p @ b).double()) / evals)
        c = c.to(b.dtype)
        self._last_c = c
        return c @ p, c @ hp

    def image_of_last_guess(self) -> Tensor | None:
        """A x₀ (flat) of the last `initial_guess` x₀ = P c, from the pairs' images; None when
        some pair came without one (or there was no guess)."""
        if self._last_c is None or self._img is None or not self._img_ok:
            return None
        return self._last_c @ self._img[: self._count]
