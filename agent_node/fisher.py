"""KL divergence of the factored policy and its Hessian-vector product (paper eq. 14, H̄^q).

For categorical heads the Hessian of the mean KL at θ = θ_old is the Fisher matrix
F = (1/M) Σ_m Σₙ G_{mn}ᵀ (diag pₘₙ − pₘₙpₘₙᵀ) G_{mn}, with G_{mn} = ∂logits_{mn}/∂θ. The
product Fv therefore costs one Jacobian-vector product and one vector-Jacobian product of the
logits, and no second derivatives (the curvature of the logits is multiplied by ∂KL/∂logits,
which vanishes at θ_old).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.func import jvp, vjp

from agent_node.linearised import LinearisedMLP, fisher_cotangent
from agent_node.policy import FactoredPolicy, head_logits


def mean_kl(policy: FactoredPolicy, theta: Tensor, obs: Tensor, logits_old: Tensor) -> Tensor:
    """(1/M) Σ_m Σₙ KL(π_old(·|o_m)ⁿ ‖ π(·|o_m;θ)ⁿ): the KL of the whole factored policy (eq. 8).

    Args:
        theta: (D,); obs: (M, obs_dim); logits_old: (M, N, A) logits at θ_old (held fixed).
    Returns:
        scalar tensor, differentiable in θ.
    """
    return kl_of_logits(logits_old, head_logits(policy, theta, obs))


def kl_of_logits(logits_old: Tensor, logits: Tensor) -> Tensor:
    """Mean over samples of Σₙ KL(softmax(logits_old)ⁿ ‖ softmax(logits)ⁿ); both (M, N, A)."""
    logp_old = torch.log_softmax(logits_old.detach(), dim=-1)
    logp = torch.log_softmax(logits, dim=-1)
    return (logp_old.exp() * (logp_old - logp)).sum(dim=(-1, -2)).mean()


def make_fisher_vector_product(
    policy: FactoredPolicy,
    theta_old: Tensor,
    obs: Tensor,
    damping: float,
    stride: int = 1,
    closed_form: bool = True,
) -> Callable[[Tensor], Tensor]:
    """Build v ↦ (∇²_θ mean_kl at θ_old + damping·I) v, the curvature of the trust region.

    Args:
        theta_old: (D,) the point the Hessian is taken at.
        obs: (M, obs_dim) samples; only every `stride`-th one is used (Fisher sub-sampling).
        damping: added multiple of the identity (keeps CG well posed).
        stride: sample stride ≥ 1.
        closed_form: use `LinearisedMLP` (True) or torch.func jvp/vjp (False); equal results.
    Returns:
        fvp: v (D,) → (D,).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if damping < 0:
        raise ValueError(f"damping must be >= 0, got {damping}")
    obs_s = obs[::stride]
    n_used = obs_s.shape[0]
    if closed_form:
        lin = LinearisedMLP(policy, theta_old, obs_s)
        lin_probs = torch.softmax(lin.logits, dim=-1)

        def fvp_closed(v: Tensor) -> Tensor:
            return lin.vjp(fisher_cotangent(lin_probs, lin.jvp(v))) / n_used + damping * v

        return fvp_closed

    def logits_of(th: Tensor) -> Tensor:
        return head_logits(policy, th, obs_s)

    logits_old, vjp_fn = vjp(logits_of, theta_old)
    probs = torch.softmax(logits_old.detach(), dim=-1)

    def fvp(v: Tensor) -> Tensor:
        _, u = jvp(logits_of, (theta_old,), (v,))
        g = fisher_cotangent(probs, u)
        (fv,) = vjp_fn(g / n_used)
        return fv + damping * v

    return fvp


def fisher_vector_product(
    policy: FactoredPolicy,
    theta_old: Tensor,
    obs: Tensor,
    v: Tensor,
    damping: float = 0.0,
    stride: int = 1,
    closed_form: bool = True,
) -> Tensor:
    """(H̄ + damping·I) v for the mean-KL Hessian H̄ at θ_old. v: (D,) → (D,)."""
    return make_fisher_vector_product(policy, theta_old, obs, damping, stride, closed_form)(v)
