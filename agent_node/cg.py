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


class _GalerkinSpan:
    """The last `size` pairs (p, q) of a recycler, each divided by ‖p‖, in ring buffers, with
    their Gram matrix G[i, j] = p_i·H̄p_j kept up to date one row per `_push` (so a guess costs
    O(k·D), not the O(k²·D) of a new Gram), and the Galerkin coefficients of a right-hand side.
    What q is (H̄p, or Jp) and how a Gram row is formed is the subclass's."""

    def __init__(self, size: int, rcond: float) -> None:
        if size < 1:
            raise ValueError(f"recycler size must be >= 1, got {size}")
        self.size, self.rcond = size, rcond
        self._p: Tensor | None = None
        self._q: Tensor | None = None
        self._gram = torch.zeros(size, size, dtype=torch.float64)
        self._count = 0
        self._next = 0

    def __len__(self) -> int:
        return self._count

    def _push(self, p: Tensor, q: Tensor) -> int | None:
        """Store (p, q)/‖p‖ in the next slot; its index, or None when p = 0 (not stored)."""
        norm = torch.linalg.vector_norm(p)
        if norm.item() == 0.0:
            return None
        if self._p is None:
            self._p = p.new_zeros(self.size, p.numel())
            self._q = q.new_zeros(self.size, q.numel())
        i = self._next
        self._p[i] = p.reshape(-1) / norm
        self._q[i] = q.reshape(-1) / norm
        self._count = min(self._count + 1, self.size)
        self._next = (i + 1) % self.size
        return i

    def _set_gram_row(self, i: int, row: Tensor) -> None:
        n = self._count
        self._gram[:n, i] = row.double()
        self._gram[i, :n] = row.double()

    def _coefficients(self, pb: Tensor) -> Tensor | None:
        """c with (PᵀH̄P) c = pb (k,), the eigenvalues below rcond·max dropped; None if none
        is left (or the span is empty)."""
        if self._count == 0:
            return None
        evals, evecs = torch.linalg.eigh(self._gram[: self._count, : self._count])
        keep = evals > self.rcond * evals.max().clamp_min(0.0)
        if not bool(keep.any()):
            return None
        evals, evecs = evals[keep], evecs[:, keep]
        return (evecs @ ((evecs.T @ pb.double()) / evals)).to(pb.dtype)


class KrylovRecycler(_GalerkinSpan):
    """Galerkin initial guesses for a sequence of solves H xₖ = bₖ with one fixed H.

    Within one policy iteration every ADMM activation solves with the same H̄ (θ_old and the
    samples are fixed) and a right-hand side V that changes a little per activation. The
    recycler keeps the last `size` pairs (p, Hp) (CG's search directions and earlier solutions,
    each normalised) and proposes x₀ = P c with (PᵀHP) c = Pᵀb: the H-norm-best point of their
    span. It contains the previous solution, so x₀ is never worse (in the H-norm) than the
    plain warm start, and H x₀ = (HP) c comes without a product.
    """

    def __init__(self, size: int, rcond: float = 1e-8) -> None:
        super().__init__(size, rcond)

    def add(self, p: Tensor, hp: Tensor) -> None:
        """Remember a direction p (D,) and its product Hp (D,); the oldest leaves when full."""
        i = self._push(p, hp)
        if i is None:
            return
        n, ps, hps = self._count, self._p, self._q
        # H is symmetric: p_j·Hp_i = p_i·Hp_j; average the two float products
        self._set_gram_row(i, 0.5 * (ps[:n] @ hps[i] + hps[:n] @ ps[i]))

    def initial_guess(self, b: Tensor) -> tuple[Tensor, Tensor] | None:
        """(x₀, H x₀) for H x = b from the remembered span, or None when it is empty."""
        n = self._count
        c = self._coefficients(self._p[:n] @ b) if n else None
        if c is None:
            return None
        return c @ self._p[:n], c @ self._q[:n]


class GaussNewtonRecycler(_GalerkinSpan):
    """`KrylovRecycler` for the solves (G + εI) sₖ = Jᵀwₖ/M of `gauss_newton_cg`, G = JᵀJ/M.

    It keeps the pairs (p, Jp) instead of (p, H̄p): PᵀH̄P = (JP)(JP)ᵀ/M + εPPᵀ, the projected
    right-hand side PᵀV = (JP)w/M and the guess's image Jx₀ = (JP)ᵀc all come from the images,
    so a guess needs neither V nor a product (and CG's last direction needs no H̄p to be kept).

    Args:
        size: pairs kept.
        damping: ε of H̄ = G + εI.
        rcond: eigenvalues of PᵀH̄P below rcond·max are dropped.
    """

    def __init__(self, size: int, damping: float, rcond: float = 1e-8) -> None:
        if damping < 0:
            raise ValueError(f"damping must be >= 0, got {damping}")
        super().__init__(size, rcond)
        self.damping = damping
        self._image_shape: tuple[int, ...] | None = None

    def add(self, p: Tensor, jp: Tensor) -> None:
        """Remember a direction p (D,) and its image Jp (H, M); the oldest leaves when full."""
        if self._image_shape is not None and tuple(jp.shape) != self._image_shape:
            raise ValueError(f"image must be {self._image_shape}, got {tuple(jp.shape)}")
        i = self._push(p, jp)
        if i is None:
            return
        self._image_shape = tuple(jp.shape)
        n, ps, images = self._count, self._p, self._q
        m = jp.shape[-1]
        self._set_gram_row(i, images[:n] @ images[i] / m + self.damping * (ps[:n] @ ps[i]))

    def initial_guess(self, w: Tensor) -> tuple[Tensor, Tensor] | None:
        """(x₀ (D,), Jx₀ (H, M)) for (G + εI) s = Jᵀw/M, w (H, M), or None when empty."""
        if self._count == 0:
            return None
        if tuple(w.shape) != self._image_shape:
            raise ValueError(f"weights must be {self._image_shape}, got {tuple(w.shape)}")
        n, images = self._count, self._q[: self._count]
        c = self._coefficients(images @ w.reshape(-1) / w.shape[-1])
        if c is None:
            return None
        return c @ self._p[:n], (c @ images).view(self._image_shape)


@dataclass(frozen=True)
class GaussNewtonSolve:
    """Solution and diagnostics of one `gauss_newton_cg` solve."""

    x: Tensor
    """(D,) approximate solution s."""
    image: Tensor
    """(H, M) J x, the log-ratio change of the step x (eq. 17), without a product of its own."""
    iterations: int
    """CG directions taken (one JVP each, and one VJP each where another direction or the
    `tol` test followed)."""
    residual: float
    """‖V − H̄x‖ / ‖V‖ at exit when the solve computed it (it stopped on `tol`, the start was
    exact, or V = 0); NaN when it stopped at `iters` without knowing ‖V‖ or the exit residual:
    the last direction skips the product H̄p that the exit residual would cost."""


def gauss_newton_cg(
    jvp: Callable[[Tensor], Tensor],
    vjp: Callable[[Tensor], Tensor],
    w: Tensor,
    damping: float,
    iters: int,
    tol: float = 1e-10,
    x0: Tensor | None = None,
    image0: Tensor | None = None,
    record: Callable[[Tensor, Tensor], None] | None = None,
) -> GaussNewtonSolve:
    """Solve (G + εI) s = V with G = (1/M) JᵀJ (eq. 32) and V = (1/M) Jᵀw (eq. 19) by CG.

    The ADMM primal step's system (eq. 33), with its products taken through the sample space:
    r₀ = V − H̄x₀ = Jᵀ(w − Jx₀)/M − εx₀ is one VJP; each direction p costs its JVP Jp, which
    gives p·H̄p = ‖Jp‖²/M + ε‖p‖² (the step length) and the image Jx = Jx₀ + Σ αₖJpₖ; only
    a direction that another follows needs H̄p, one more VJP. Hence 2·iters products where
    `conjugate_gradient` on H̄ with V formed costs 1 + 2·iters, along the same iterates (in
    exact arithmetic). Vᵀs = w·(Js)/M, the closed form's scale, comes from the image.

    The stop is `conjugate_gradient`'s, ‖r‖ ≤ tol·‖V‖. From a start with iters = 1 it is not
    tested (‖V‖ would cost the VJP the single direction saves: that direction is taken); from
    a start with iters > 1, ‖V‖ costs one more VJP (2·iters + 1 products).

    Args:
        jvp: x (D,) → Jx (H, M).
        vjp: u (H, M) → Jᵀu (D,), unscaled.
        w: (H, M) the weights of V.
        damping: ε ≥ 0 (ε > 0 makes H̄ positive definite).
        iters: maximum directions.
        tol: stop once ‖r‖ ≤ tol·‖V‖.
        x0, image0: a start (D,) and its image Jx₀ (H, M), e.g. `GaussNewtonRecycler`'s
            guess or the previous solution (both or neither).
        record: called with every direction p and its image Jp (for recycling).
    """
    if (x0 is None) != (image0 is None):
        raise ValueError("give x0 and its image image0 together, or neither")
    if damping < 0 or iters < 0:
        raise ValueError(f"need damping >= 0 and iters >= 0, got {damping} and {iters}")
    m = w.shape[-1]
    if x0 is None:
        r = vjp(w) / m
        x, image = torch.zeros_like(r), torch.zeros_like(w)
        v_norm = torch.linalg.vector_norm(r).item()
    else:
        if image0.shape != w.shape:
            raise ValueError(f"image0 must be {tuple(w.shape)}, got {tuple(image0.shape)}")
        r = vjp(w - image0) / m - damping * x0
        x, image = x0.clone(), image0.clone()
        v_norm = torch.linalg.vector_norm(vjp(w)).item() / m if iters > 1 else None
    if v_norm == 0.0:
        return GaussNewtonSolve(torch.zeros_like(r), torch.zeros_like(w), 0, 0.0)
    threshold = -1.0 if v_norm is None else (tol * v_norm) ** 2
    rr = torch.dot(r, r)
    if rr.item() == 0.0:  # the start solves the system exactly: no direction to take
        return GaussNewtonSolve(x, image, 0, 0.0)
    if rr.item() <= threshold or iters == 0:
        residual = float("nan") if v_norm is None else rr.sqrt().item() / v_norm
        return GaussNewtonSolve(x, image, 0, residual)
    p = r
    done = 0
    while done < iters:
        jp = jvp(p)
        if record is not None:
            record(p, jp)
        php = torch.dot(jp.reshape(-1), jp.reshape(-1)) / m + damping * torch.dot(p, p)
        if php.item() <= 0.0:  # p in the null space of an undamped H̄: no step along it
            break
        alpha = rr / php
        x = x + alpha * p
        image = image + alpha * jp
        done += 1
        if done == iters:
            break
        r = r - alpha * (vjp(jp) / m + damping * p)
        rr_new = torch.dot(r, r)
        if rr_new.item() <= threshold:
            return GaussNewtonSolve(x, image, done, rr_new.sqrt().item() / v_norm)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return GaussNewtonSolve(x, image, done, float("nan"))
