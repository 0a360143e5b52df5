"""KL divergence of the factored policy and its Hessian-vector product (paper eq. 14, H̄^q).

The Hessian of the mean KL at θ = θ_old is the Fisher matrix
F = (1/M) Σ_m Σₙ G_{mn}ᵀ F_η,mn G_{mn}, with G_{mn} = ∂η_{mn}/∂θ the Jacobian of head n's
distribution parameters and F_η the family's metric (`HeadDistribution.fisher`):
diag pₘₙ − pₘₙpₘₙᵀ on the logits of categorical heads; diag(1/σ²) on the means and 2 on the
log-stds of diagonal Gaussian heads (no cross terms), so that for those F is exactly
J_μᵀ diag(1/σ²) J_μ on the body and 2·I on the log-std block. The product Fv therefore costs
one Jacobian-vector product and one vector-Jacobian product of η, and no second derivatives
(the curvature of η is multiplied by ∂KL/∂η, which vanishes at θ_old).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torch.func import jvp, vjp

from agent_node.heads import kl_of_logits
from agent_node.linearised import LinearisedMLP, ScoreJacobian
from agent_node.log_ratio import AutogradJacobian
from agent_node.policy import HeadPolicy, head_params

__all__ = [
    "fisher_vector_product",
    "gauss_newton_product",
    "head_mask",
    "kl_of_logits",
    "make_fisher_vector_product",
    "make_gauss_newton_product",
    "mean_kl",
]


def mean_kl(policy: HeadPolicy, theta: Tensor, obs: Tensor, params_old: Tensor) -> Tensor:
    """(1/M) Σ_m Σₙ KL(π_old(·|o_m)ⁿ ‖ π(·|o_m;θ)ⁿ): the KL of the whole factored policy (eq. 8).

    Closed form per family (`HeadDistribution.kl`): categorical, or diagonal Gaussian
    Σᵢ log σᵢ/σ_old,ᵢ + (σ_old,ᵢ² + (μ_old,ᵢ − μᵢ)²)/(2σᵢ²) − ½.

    Args:
        theta: (D,); obs: (M, obs_dim); params_old: (M, N, P) head parameters η at θ_old
            (`head_params`; the logits of categorical heads), held fixed.
    Returns:
        scalar tensor, differentiable in θ.
    """
    return policy.family.mean_kl(params_old, head_params(policy, theta, obs))


def head_mask(n_heads: int, heads: Sequence[int] | None) -> Tensor | None:
    """(N, 1) ones on `heads`, zeros elsewhere; None for all heads (no masking)."""
    if heads is None:
        return None
    if not heads or any(not 0 <= n < n_heads for n in heads):
        raise ValueError(f"heads {list(heads)} must be a non-empty subset of 0..{n_heads - 1}")
    mask = torch.zeros(n_heads, 1)
    mask[list(heads)] = 1.0
    return mask


def make_fisher_vector_product(
    policy: HeadPolicy,
    theta_old: Tensor,
    obs: Tensor,
    damping: float,
    stride: int = 1,
    closed_form: bool = True,
    heads: Sequence[int] | None = None,
) -> Callable[[Tensor], Tensor]:
    """Build v ↦ (∇²_θ mean_kl at θ_old + damping·I) v, the curvature of the trust region.

    Args:
        theta_old: (D,) the point the Hessian is taken at.
        obs: (M, obs_dim) samples; only every `stride`-th one is used (Fisher sub-sampling).
        damping: added multiple of the identity (keeps CG well posed).
        stride: sample stride ≥ 1.
        closed_form: use `LinearisedMLP` (True) or torch.func jvp/vjp (False); equal results.
        heads: the KL of these heads only (None: all N), e.g. the acting head alone.
    Returns:
        fvp: v (D,) → (D,).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if damping < 0:
        raise ValueError(f"damping must be >= 0, got {damping}")
    mask = head_mask(policy.n_heads, heads)
    obs_s = obs[::stride]
    n_used = obs_s.shape[0]
    if closed_form:
        lin = LinearisedMLP(policy, theta_old, obs_s)
        lin_metric = policy.family.fisher(lin.outputs)

        def fvp_closed(v: Tensor) -> Tensor:
            u = lin.jvp(v) if mask is None else lin.jvp(v) * mask
            return lin.vjp(lin_metric(u)) / n_used + damping * v

        return fvp_closed

    def params_of(th: Tensor) -> Tensor:
        return head_params(policy, th, obs_s)

    params_old, vjp_fn = vjp(params_of, theta_old)
    metric = policy.family.fisher(params_old.detach())

    def fvp(v: Tensor) -> Tensor:
        _, u = jvp(params_of, (theta_old,), (v,))
        g = metric(u if mask is None else u * mask)
        (fv,) = vjp_fn(g / n_used)
        return fv + damping * v

    return fvp


def make_gauss_newton_product(
    policy: HeadPolicy,
    theta_old: Tensor,
    obs: Tensor,
    actions: Tensor,
    damping: float,
    closed_form: bool = True,
    heads: Sequence[int] | None = None,
) -> Callable[[Tensor], Tensor]:
    """Build v ↦ (G + damping·I) v with G = (1/M) Σₙ JⁿᵀJⁿ (paper eq. 32).

    Jⁿ (M, D) is the Jacobian at θ_old of head n's log-probabilities of the sampled actions.
    G is the quadratic form of the linearised consensus penalty (‖Jⁿx‖²/M) and an unbiased
    sample estimate of the Fisher (E over a ∼ π_old of (∇log π(a)·x)²), of rank ≤ N·M.
    One Jacobian product each way per product, on all M samples (`ScoreJacobian`: one matrix
    product per layer each; through autograd, a JVP and a VJP).

    Args:
        obs: (M, obs_dim); actions: (M, N) int64 or (M, N, d) float (Gaussian heads);
        damping: ε ≥ 0;
        heads: the sum over these heads only (None: all N).
    Returns:
        gvp: v (D,) → (D,).
    """
    jac = (
        ScoreJacobian(LinearisedMLP(policy, theta_old, obs), actions, heads)
        if closed_form
        else AutogradJacobian(policy, theta_old, obs, actions, heads)
    )
    return gauss_newton_product(jac, damping)


def gauss_newton_product(
    jac: ScoreJacobian | AutogradJacobian, damping: float
) -> Callable[[Tensor], Tensor]:
    """v ↦ (G + damping·I) v, G = (1/M) Σ_{n ∈ jac.heads} JⁿᵀJⁿ (eq. 32); v (D,) → (D,)."""
    if damping < 0:
        raise ValueError(f"damping must be >= 0, got {damping}")

    def gvp(v: Tensor) -> Tensor:
        return jac.vjp(jac.jvp(v)) / jac.n_samples + damping * v

    return gvp


def fisher_vector_product(
    policy: HeadPolicy,
    theta_old: Tensor,
    obs: Tensor,
    v: Tensor,
    damping: float = 0.0,
    stride: int = 1,
    closed_form: bool = True,
) -> Tensor:
    """(H̄ + damping·I) v for the mean-KL Hessian H̄ at θ_old. v: (D,) → (D,)."""
    return make_fisher_vector_product(policy, theta_old, obs, damping, stride, closed_form)(v)
