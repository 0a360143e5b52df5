"""The distribution family of a factored policy's heads: categorical or diagonal Gaussian.

Head n of agent q's policy π^q(aⁿ | o^q) is a distribution over agent n's action whose
parameters the network computes per sample: η (M, N, P), the *head parameters*. For a
categorical head (Discrete actions) η is its A logits; for a diagonal Gaussian head (Box
actions of d entries) η is its mean μ (d entries, from the network's body) followed by its
log-std log σ (d entries, a state-independent parameter, the same for every sample).

Everything the solvers need that depends on the family only through η is a method of a
:class:`HeadDistribution`: log π(aⁿ|o) (the consensus variables of eq. 16), the KL of the
factored policy (eq. 8), the Fisher metric in η-space (its Hessian at θ_old, eq. 14's H̄),
the score ∂log π(aⁿ|o)/∂η (the Jacobians Jⁿ of eqs. 17–19 and the product G of eq. 32) and
sampling. The network's part of every product is the Jacobian ∂η/∂θ (`agent_node.linearised`),
the same for both families, so fisher.py, log_ratio.py, linearised.py, learner.py and trpo.py
have one code path.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def log_probs_of_actions(logits: Tensor, actions: Tensor) -> Tensor:
    """logits (M, N, A), actions (M, N) int64 → (N, M) log π(aⁿ_m | o_m) (categorical heads)."""
    logp = torch.log_softmax(logits, dim=-1)
    return logp.gather(-1, actions.unsqueeze(-1)).squeeze(-1).T


def kl_of_logits(logits_old: Tensor, logits: Tensor) -> Tensor:
    """Mean over samples of Σₙ KL(softmax(logits_old)ⁿ ‖ softmax(logits)ⁿ); both (M, N, A)."""
    logp_old = torch.log_softmax(logits_old.detach(), dim=-1)
    logp = torch.log_softmax(logits, dim=-1)
    return (logp_old.exp() * (logp_old - logp)).sum(dim=(-1, -2)).mean()


def action_scores(logits: Tensor, actions: Tensor) -> Tensor:
    """∂ log π(aⁿ_m|o_m) / ∂logits_mn = onehot(aⁿ_m) − pₘₙ: logits (M, N, A), actions (M, N) →
    (M, N, A). ``LinearisedMLP.vjp(w.T[..., None] * scores)`` is Σₙ Jⁿᵀwⁿ in one backward pass."""
    probs = torch.softmax(logits, dim=-1)
    return torch.zeros_like(probs).scatter_(-1, actions.unsqueeze(-1), 1.0) - probs


def fisher_cotangent(probs: Tensor, u: Tensor) -> Tensor:
    """(diag p − ppᵀ) u per sample and head: the categorical Fisher in logit space."""
    return probs * (u - (probs * u).sum(dim=-1, keepdim=True))


class HeadDistribution(ABC):
    """One family of head distributions, on head parameters η (..., N, P).

    Attributes:
        param_size: P, entries of η per head.
        body_size: P_b ≤ P, the leading entries of η that the network's body computes; the
            other P − P_b are state-independent parameters of shape (N, P − P_b), stored after
            the body's in θ (`HeadPolicy.extra_name`).
        numpy_dtype: the dtype of sampled actions as the environment takes them.
    """

    param_size: int
    body_size: int
    numpy_dtype: type

    @property
    def extra_size(self) -> int:
        """P − P_b, the state-independent entries of η per head (0: none)."""
        return self.param_size - self.body_size

    @abstractmethod
    def action_shape(self, n_samples: int, n_heads: int) -> tuple[int, ...]:
        """The shape of a joint action array of these heads: (M, N) or (M, N, d)."""

    @abstractmethod
    def log_prob(self, eta: Tensor, actions: Tensor) -> Tensor:
        """log π(aⁿ_m | o_m) per head and sample: η (M, N, P), actions → (N, M)."""

    @abstractmethod
    def kl(self, eta_old: Tensor, eta: Tensor) -> Tensor:
        """KL(π_old(·|o_m)ⁿ ‖ π(·|o_m)ⁿ) per sample and head: η_old, η (M, N, P) → (M, N)."""

    def mean_kl(self, eta_old: Tensor, eta: Tensor) -> Tensor:
        """(1/M) Σ_m Σₙ KL of the factored policy (eq. 8), η_old held fixed: scalar."""
        return self.kl(eta_old.detach(), eta).sum(-1).mean()

    def evaluator(
        self, eta_old: Tensor, actions: Tensor
    ) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """η ↦ (log π(aⁿ_m|o_m) (N, M), per-head KL from η_old (M, N)) with the old side's
        work done once (the learner evaluates many θ against one θ_old)."""
        eta_old = eta_old.detach()
        return lambda eta: (self.log_prob(eta, actions), self.kl(eta_old, eta))

    @abstractmethod
    def fisher(self, eta_old: Tensor) -> Callable[[Tensor], Tensor]:
        """u ↦ F_η u, the Hessian of Σₙ KL(π_old ‖ π) in η at η = η_old, per sample and
        head (the Fisher metric of the family): u (M, N, P) → (M, N, P)."""

    @abstractmethod
    def score(self, eta: Tensor, actions: Tensor) -> Tensor:
        """∂ log π(aⁿ_m|o_m) / ∂η_mn: η (M, N, P), actions → (M, N, P)."""

    @abstractmethod
    def sample(self, eta: Tensor, generator: torch.Generator) -> Tensor:
        """One action per sample and head: η (B, H, P) → (B, H) int64 or (B, H, d) float."""


class CategoricalHeads(HeadDistribution):
    """Categorical heads over A actions, η = logits (..., N, A) (padded heads included:
    their padding logits make probability, score and curvature exactly 0)."""

    numpy_dtype = np.int64

    def __init__(self, n_actions: int) -> None:
        self.param_size = self.body_size = n_actions

    def action_shape(self, n_samples: int, n_heads: int) -> tuple[int, ...]:
        return (n_samples, n_heads)

    def log_prob(self, eta: Tensor, actions: Tensor) -> Tensor:
        """logits (M, N, A), actions (M, N) int64 → (N, M)."""
        return log_probs_of_actions(eta, actions)

    def kl(self, eta_old: Tensor, eta: Tensor) -> Tensor:
        logp_old = torch.log_softmax(eta_old, dim=-1)
        return (logp_old.exp() * (logp_old - torch.log_softmax(eta, dim=-1))).sum(-1)

    def mean_kl(self, eta_old: Tensor, eta: Tensor) -> Tensor:
        return kl_of_logits(eta_old, eta)

    def evaluator(
        self, eta_old: Tensor, actions: Tensor
    ) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        logp_old = torch.log_softmax(eta_old.detach(), -1)
        probs_old = logp_old.exp()
        index = actions.unsqueeze(-1)

        def evaluate(eta: Tensor) -> tuple[Tensor, Tensor]:
            logp = torch.log_softmax(eta, dim=-1)
            return logp.gather(-1, index).squeeze(-1).T, (probs_old * (logp_old - logp)).sum(-1)

        return evaluate

    def fisher(self, eta_old: Tensor) -> Callable[[Tensor], Tensor]:
        """(diag p − ppᵀ) u per sample and head."""
        probs = torch.softmax(eta_old.detach(), dim=-1)
        return lambda u: fisher_cotangent(probs, u)

    def score(self, eta: Tensor, actions: Tensor) -> Tensor:
        """onehot(aⁿ_m) − pₘₙ."""
        return action_scores(eta, actions)

    def sample(self, eta: Tensor, generator: torch.Generator) -> Tensor:
        probs = torch.softmax(eta, dim=-1)
        flat = probs.reshape(-1, eta.shape[-1])
        return torch.multinomial(flat, 1, generator=generator).view(eta.shape[0], -1)


class GaussianHeads(HeadDistribution):
    """Diagonal Gaussian heads over d-entry real actions: η = [μ (d), log σ (d)] (..., N, 2d).

    π(aⁿ|o) = Πᵢ N(aⁿᵢ; μᵢ(o), σᵢ²) with μ from the network's body and log σ a
    state-independent parameter (N, d) (as TRPO's Gaussian policies), so P = 2d, P_b = d.

    Actions are the *unclipped* samples: log π is the density of the sample drawn, and the
    environment clips it to its Box (the clip is part of the environment, not of the policy).
    """

    numpy_dtype = np.float32

    def __init__(self, action_dim: int) -> None:
        if action_dim < 1:
            raise ValueError(f"a Gaussian head needs >= 1 action entry, got {action_dim}")
        self.action_dim = action_dim
        self.param_size, self.body_size = 2 * action_dim, action_dim

    def split(self, eta: Tensor) -> tuple[Tensor, Tensor]:
        """η (..., 2d) → μ (..., d), log σ (..., d)."""
        return eta[..., : self.action_dim], eta[..., self.action_dim :]

    def action_shape(self, n_samples: int, n_heads: int) -> tuple[int, ...]:
        return (n_samples, n_heads, self.action_dim)

    def log_prob(self, eta: Tensor, actions: Tensor) -> Tensor:
        """η (M, N, 2d), actions (M, N, d) → (N, M): Σᵢ −½zᵢ² − log σᵢ − ½log 2π, z = (a − μ)/σ."""
        mean, log_std = self.split(eta)
        z = (actions.to(mean.dtype) - mean) * torch.exp(-log_std)
        return (-0.5 * z * z - log_std - LOG_SQRT_2PI).sum(-1).T

    def kl(self, eta_old: Tensor, eta: Tensor) -> Tensor:
        """Σᵢ log σᵢ/σ_old,ᵢ + (σ_old,ᵢ² + (μ_old,ᵢ − μᵢ)²)/(2σᵢ²) − ½ (closed form)."""
        mean_old, log_std_old = self.split(eta_old)
        mean, log_std = self.split(eta)
        z = (mean_old - mean) * torch.exp(-log_std)
        ratio = torch.exp(2.0 * (log_std_old - log_std))
        return (0.5 * (ratio + z * z - 1.0) + log_std - log_std_old).sum(-1)

    def fisher(self, eta_old: Tensor) -> Callable[[Tensor], Tensor]:
        """diag(1/σ², …, 2, …) u: μ entries weighted by 1/σ², log σ entries by 2, no cross
        terms (the exact Hessian of the Gaussian KL in (μ, log σ) at η_old)."""
        _, log_std = self.split(eta_old.detach())
        inv_var = torch.exp(-2.0 * log_std)
        d = self.action_dim
        return lambda u: torch.cat([u[..., :d] * inv_var, 2.0 * u[..., d:]], dim=-1)

    def score(self, eta: Tensor, actions: Tensor) -> Tensor:
        """[(a − μ)/σ², ((a − μ)/σ)² − 1] per entry."""
        mean, log_std = self.split(eta)
        inv_std = torch.exp(-log_std)
        z = (actions.to(mean.dtype) - mean) * inv_std
        return torch.cat([z * inv_std, z * z - 1.0], dim=-1)

    def sample(self, eta: Tensor, generator: torch.Generator) -> Tensor:
        """μ + σ·ε, ε ∼ N(0, I) from `generator`, unclipped: (B, H, 2d) → (B, H, d)."""
        mean, log_std = self.split(eta)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + torch.exp(log_std) * noise
