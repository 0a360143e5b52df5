"""Agent q's networks: the factored local policy π^q(a | o^q) = Π_n π^q(aⁿ | o^q) and the critic.

The policy maps the agent's own observation to N heads, one per agent (paper §IV-A, the
factored form of Theorem 1): categorical heads for Discrete actions (`FactoredPolicy`) or
diagonal Gaussian heads for Box actions (`GaussianPolicy`), both a `HeadPolicy` whose heads'
parameters η (M, N, P) a `HeadDistribution` (`agent_node.heads`) turns into log-probabilities,
KLs, Fisher metrics, scores and samples. The agent *acts* with its own head; the other heads
exist only to reach consensus on log-likelihood ratios with its neighbours.

All maths in this package treats the policy as a function of a flat parameter vector θ ∈ R^D
(`flat_params`, `set_flat_params`, `head_params`), so solvers can work on plain tensors.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.func import functional_call

from agent_node.heads import (
    CategoricalHeads,
    GaussianHeads,
    HeadDistribution,
    log_probs_of_actions,
)
from run_contract.spaces import ActionSpace

__all__ = [
    "Critic",
    "FactoredPolicy",
    "GaussianPolicy",
    "HeadParameter",
    "HeadPolicy",
    "PAD_LOGIT",
    "check_action_spaces",
    "flat_params",
    "head_log_probs",
    "head_logits",
    "head_params",
    "log_probs_of_actions",
    "make_policy",
    "mlp",
    "sample_actions",
    "set_flat_params",
    "unflatten",
]


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """A feed-forward network with SELU hidden units (the paper's two layers of 128 by default)."""
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        layers += [nn.Linear(last, width), nn.SELU()]
        last = width
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


PAD_LOGIT = -1e9
"""logit of the padding actions of a head with fewer than A choices: exp() is exactly 0 in
float32 and float64, so they are never sampled and carry no probability, KL, score or
curvature, while every array keeps the shape (M, N, A)."""


class HeadPolicy(nn.Module):
    """Observation (M, obs_dim) → head parameters η (M, N, P) of N heads of one `family`.

    ``body`` is a Linear/SELU stack whose output (M, N·P_b) gives each head's first P_b
    entries of η; a family with state-independent entries (P_b < P) keeps them in the
    parameter named `extra_name`, of shape (N, P − P_b), registered after the body so that
    θ = (body parameters, extra) in `parameters()` order.
    """

    family: HeadDistribution
    """the heads' distribution family."""
    extra_name: str | None = None
    """the name (in `named_parameters`) of the state-independent entries of η; None if none."""
    obs_dim: int
    n_heads: int
    body: nn.Sequential

    def shape_params(self, out: Tensor, extra: Tensor | None) -> Tensor:
        """The body's output (..., N·P_b) and the extra parameters (N, P − P_b) → η (..., N, P)."""
        raise NotImplementedError


class FactoredPolicy(HeadPolicy):
    """Observation (M, obs_dim) → logits (M, N, A): N categorical heads over A actions each.

    Heads may have different numbers of actions (agents with different action spaces): A is the
    largest, and a head with A_n < A choices has its last A − A_n logits fixed at
    :data:`PAD_LOGIT` (``logit_pad``, a buffer, not a parameter).

    Args:
        obs_dim: size of the agent's own observation.
        n_heads: N, the number of agents whose actions are modelled.
        n_actions: A, actions per agent (5 in the particle tasks), or one count per head.
        hidden: hidden layer widths.
    """

    def __init__(
        self,
        obs_dim: int,
        n_heads: int,
        n_actions: int | Sequence[int],
        hidden: Sequence[int] = (128, 128),
    ) -> None:
        super().__init__()
        counts = [n_actions] * n_heads if isinstance(n_actions, int) else list(n_actions)
        if obs_dim < 1 or n_heads < 1 or len(counts) != n_heads or min(counts, default=0) < 2:
            raise ValueError(
                f"need obs_dim >= 1, n_heads >= 1 and n_heads action counts >= 2; got "
                f"{obs_dim}, {n_heads}, {n_actions}"
            )
        self.obs_dim, self.n_heads, self.n_actions = obs_dim, n_heads, max(counts)
        self.head_actions: tuple[int, ...] = tuple(counts)
        """A_n, the number of actions of each head."""
        self.family = CategoricalHeads(self.n_actions)
        self.body = mlp(obs_dim, hidden, n_heads * self.n_actions)
        pad = torch.zeros(n_heads, self.n_actions)
        for n, count in enumerate(counts):
            pad[n, count:] = PAD_LOGIT
        self.logit_pad: Tensor | None
        self.register_buffer("logit_pad", pad if min(counts) < self.n_actions else None)

    def shape_logits(self, out: Tensor) -> Tensor:
        """The body's output (..., N·A) as logits (..., N, A), padding heads' missing actions."""
        logits = out.view(*out.shape[:-1], self.n_heads, self.n_actions)
        if self.logit_pad is None:
            return logits
        return logits + self.logit_pad.to(logits.dtype)

    def shape_params(self, out: Tensor, extra: Tensor | None = None) -> Tensor:
        """η = the logits (..., N, A); categorical heads have no extra parameters."""
        return self.shape_logits(out)

    def forward(self, obs: Tensor) -> Tensor:
        return self.shape_logits(self.body(obs))


class HeadParameter(nn.Module):
    """A state-independent parameter of the heads (``value``), as a submodule so that it comes
    after the body in `parameters()` order (a module's own parameters come before its
    submodules')."""

    def __init__(self, value: Tensor) -> None:
        super().__init__()
        self.value = nn.Parameter(value)


class GaussianPolicy(HeadPolicy):
    """Observation (M, obs_dim) → η (M, N, 2d): N diagonal Gaussian heads over d-entry actions.

    Head n is N(μₙ(o), diag σₙ²) with the mean μ (M, N, d) from the Linear/SELU body (output
    N·d) and log σ (N, d) a state-independent parameter (``log_std.value``, initialised to
    `log_std_init`), after the body in θ. η = [μ, log σ] per head (`GaussianHeads`).

    Args:
        obs_dim: size of the agent's own observation.
        n_heads: N, the number of agents whose actions are modelled.
        action_dim: d, the entries of every agent's Box action.
        hidden: hidden layer widths.
        log_std_init: the initial log σ of every entry.
    """

    extra_name = "log_std.value"

    def __init__(
        self,
        obs_dim: int,
        n_heads: int,
        action_dim: int,
        hidden: Sequence[int] = (128, 128),
        log_std_init: float = -0.5,
    ) -> None:
        super().__init__()
        if obs_dim < 1 or n_heads < 1 or action_dim < 1:
            raise ValueError(
                f"need obs_dim, n_heads and action_dim >= 1; got {obs_dim}, {n_heads}, {action_dim}"
            )
        self.obs_dim, self.n_heads, self.action_dim = obs_dim, n_heads, action_dim
        self.family = GaussianHeads(action_dim)
        self.body = mlp(obs_dim, hidden, n_heads * action_dim)
        self.log_std = HeadParameter(torch.full((n_heads, action_dim), float(log_std_init)))

    def shape_params(self, out: Tensor, extra: Tensor | None) -> Tensor:
        """μ (..., N·d) from the body and log σ (N, d) → η (..., N, 2d)."""
        mean = out.view(*out.shape[:-1], self.n_heads, self.action_dim)
        return torch.cat([mean, extra.to(mean.dtype).expand_as(mean)], dim=-1)

    def forward(self, obs: Tensor) -> Tensor:
        return self.shape_params(self.body(obs), self.log_std.value)


def check_action_spaces(spaces: Sequence[ActionSpace]) -> None:
    """Refuse what one run's policies cannot model: no spaces, a mix of Discrete and Box
    spaces (a policy's heads are of one family), or Box spaces of different sizes d."""
    if not spaces:
        raise ValueError("need at least one action space")
    if len({s.is_discrete for s in spaces}) > 1:
        raise ValueError(
            "all agents of a run must have Discrete action spaces or all Box ones (a policy's "
            f"heads are of one family); got kinds {[s.kind.value for s in spaces]}"
        )
    sizes = sorted({s.size for s in spaces})
    if not spaces[0].is_discrete and len(sizes) > 1:
        raise ValueError(f"Box action spaces of a run must share one size d; got sizes {sizes}")


def make_policy(
    obs_dim: int,
    spaces: Sequence[ActionSpace],
    hidden: Sequence[int] = (128, 128),
    log_std_init: float = -0.5,
) -> HeadPolicy:
    """The factored policy with one head per action space in `spaces`, its family from their
    kind (`check_action_spaces`): `FactoredPolicy` over Discrete spaces (heads of different
    sizes padded), `GaussianPolicy` over Box spaces of one size d (initial log σ
    `log_std_init`)."""
    check_action_spaces(spaces)
    if spaces[0].is_discrete:
        return FactoredPolicy(obs_dim, len(spaces), [s.size for s in spaces], hidden)
    return GaussianPolicy(obs_dim, len(spaces), spaces[0].size, hidden, log_std_init)


class Critic(nn.Module):
    """State-value estimate V(o): observation (M, obs_dim) → (M,)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (128, 128)) -> None:
        super().__init__()
        self.body = mlp(obs_dim, hidden, 1)

    def forward(self, obs: Tensor) -> Tensor:
        return self.body(obs).squeeze(-1)


def flat_params(module: nn.Module) -> Tensor:
    """All parameters of `module` as one detached vector θ of shape (D,)."""
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


def set_flat_params(module: nn.Module, theta: Tensor) -> None:
    """Write the vector θ (D,) into `module`'s parameters, in `parameters()` order."""
    total = sum(p.numel() for p in module.parameters())
    if theta.shape != (total,):
        raise ValueError(
            f"expected a parameter vector of shape ({total},), got {tuple(theta.shape)}"
        )
    offset = 0
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(theta[offset : offset + p.numel()].view_as(p))
            offset += p.numel()


def unflatten(module: nn.Module, theta: Tensor) -> dict[str, Tensor]:
    """θ (D,) → {name: tensor} shaped like `module`'s parameters (differentiable in θ)."""
    names, shapes = zip(*[(n, p.shape) for n, p in module.named_parameters()], strict=True)
    chunks = torch.split(theta, [s.numel() for s in shapes])
    return {n: c.view(s) for n, c, s in zip(names, chunks, shapes, strict=True)}


def head_params(policy: HeadPolicy, theta: Tensor, obs: Tensor) -> Tensor:
    """Every head's distribution parameters η at θ: θ (D,), obs (M, obs_dim) → (M, N, P).

    The logits (M, N, A) of categorical heads; [μ, log σ] (M, N, 2d) of Gaussian heads.
    Differentiable in θ. The Linear/SELU stack is evaluated directly on views of θ (cheaper
    than `functional_call` on this hot path); other bodies go through `functional_call`.
    """
    params = unflatten(policy, theta)
    layers = policy.body
    if not all(isinstance(m, nn.Linear | nn.SELU) for m in layers):
        return functional_call(policy, params, (obs,))
    h = obs
    for k, layer in enumerate(layers):
        if isinstance(layer, nn.Linear):
            h = torch.addmm(params[f"body.{k}.bias"], h, params[f"body.{k}.weight"].T)
        else:
            h = torch.selu(h)
    return policy.shape_params(h, params[policy.extra_name] if policy.extra_name else None)


def head_logits(policy: HeadPolicy, theta: Tensor, obs: Tensor) -> Tensor:
    """`head_params` under its categorical name: the logits (M, N, A) of categorical heads."""
    return head_params(policy, theta, obs)


def head_log_probs(policy: HeadPolicy, theta: Tensor, obs: Tensor, actions: Tensor) -> Tensor:
    """log π(aⁿ_m | o_m; θ) for every head n and sample m.

    Args:
        theta: (D,) policy parameters.
        obs: (M, obs_dim) the agent's own observations.
        actions: (M, N) int64 joint actions of categorical heads, or (M, N, d) float ones of
            Gaussian heads (column n is agent n's action).
    Returns:
        (N, M) log-probabilities (densities for Gaussian heads).
    """
    return policy.family.log_prob(head_params(policy, theta, obs), actions)


def sample_actions(
    policy: HeadPolicy,
    theta: Tensor,
    obs: Tensor,
    heads: Sequence[int],
    generator: torch.Generator,
) -> Tensor:
    """Act with some heads (an agent with its own head q; the centralized learner with all).

    obs (B, obs_dim) → actions (B, len(heads)) int64 (categorical heads) or
    (B, len(heads), d) unclipped Gaussian samples (the environment clips them to its Box;
    their log-probability is that of the unclipped sample), column k drawn from head heads[k].
    """
    with torch.no_grad():
        eta = head_params(policy, theta, obs)[:, list(heads)]
        return policy.family.sample(eta, generator)
