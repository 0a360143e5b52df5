"""Per-head log-likelihood ratios and their first-order model (paper §V-B, eqs. 16–18).

Agent q's consensus variables are the N×M log-ratios log Υⁿ(θ) = log π(aⁿ|o;θ) − log π(aⁿ|o;θ_old).
Jⁿ ∈ R^{M×D} is their Jacobian at θ_old; the ADMM step needs Jⁿx (a Jacobian-vector product) and
V = (1/M) Σₙ Jⁿᵀwⁿ (one vector-Jacobian product). Neither ever forms Jⁿ.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torch.func import jvp, vjp

from agent_node.linearised import LinearisedMLP, ScoreJacobian
from agent_node.policy import HeadPolicy, head_log_probs


def log_ratios(
    policy: HeadPolicy, theta: Tensor, obs: Tensor, actions: Tensor, logp_old: Tensor
) -> Tensor:
    """Exact log Υⁿ(θ) for every head and sample (eq. 16 without linearisation).

    Args:
        theta: (D,) parameters; obs: (M, obs_dim); actions: (M, N) int64 (categorical heads)
            or (M, N, d) float (Gaussian heads);
        logp_old: (N, M) log π(aⁿ|o;θ_old).
    Returns:
        (N, M) log-ratios.
    """
    with torch.no_grad():
        return head_log_probs(policy, theta, obs, actions) - logp_old


def linearised_log_ratios(
    policy: HeadPolicy,
    theta_old: Tensor,
    obs: Tensor,
    actions: Tensor,
    x: Tensor,
    closed_form: bool = True,
) -> Tensor:
    """Jⁿx for every head by one Jacobian-vector product (eq. 17).

    Args:
        theta_old: (D,) linearisation point; x: (D,) step θ − θ_old.
        closed_form: use `LinearisedMLP` (True) or torch.func.jvp (False); equal results.
    Returns:
        (N, M): row n is Jⁿx.
    """
    if closed_form:
        with torch.no_grad():
            return ScoreJacobian(LinearisedMLP(policy, theta_old, obs), actions).jvp(x)
    _, jx = jvp(lambda th: head_log_probs(policy, th, obs, actions), (theta_old,), (x,))
    return jx


def make_weighted_jacobian_transpose(
    policy: HeadPolicy,
    theta_old: Tensor,
    obs: Tensor,
    actions: Tensor,
    closed_form: bool = True,
) -> tuple[Tensor, Callable[[Tensor], Tensor]]:
    """Build w ↦ V = (1/M) Σₙ Jⁿᵀwⁿ at θ_old, reusable across ADMM activations (eq. 19's V).

    Args:
        closed_form: use `LinearisedMLP` (True) or torch.func.vjp (False); equal results.
    Returns:
        logp_old: (N, M) log π(aⁿ|o;θ_old), the forward pass the operator was built on.
        apply: w (N, M) → V (D,), one backward pass per call.
    """
    n_samples = obs.shape[0]
    if closed_form:
        lin = LinearisedMLP(policy, theta_old, obs)
        logp_old = policy.family.log_prob(lin.outputs, actions)
        scores = policy.family.score(lin.outputs, actions)  # ∂log π(aⁿ)/∂η (M, N, P)

        def apply_closed(w: Tensor) -> Tensor:
            # one backward pass: the TRPO baselines use this once per iteration, where the
            # per-head scores of ScoreJacobian (N backward passes to build) would not pay off
            if w.shape != logp_old.shape:
                raise ValueError(f"weights must be {tuple(logp_old.shape)}, got {tuple(w.shape)}")
            return lin.vjp(w.T.unsqueeze(-1) * scores) / n_samples

        return logp_old, apply_closed
    logp_old, vjp_fn = vjp(lambda th: head_log_probs(policy, th, obs, actions), theta_old)

    def apply(w: Tensor) -> Tensor:
        if w.shape != logp_old.shape:
            raise ValueError(f"weights must be {tuple(logp_old.shape)}, got {tuple(w.shape)}")
        (v,) = vjp_fn(w / n_samples)
        return v

    return logp_old.detach(), apply


def weighted_jacobian_transpose(
    policy: HeadPolicy,
    theta_old: Tensor,
    obs: Tensor,
    actions: Tensor,
    w: Tensor,
    closed_form: bool = True,
) -> Tensor:
    """V = (1/M) Σₙ Jⁿᵀwⁿ by one backward pass through the network. w: (N, M) → (D,)."""
    _, apply = make_weighted_jacobian_transpose(policy, theta_old, obs, actions, closed_form)
    return apply(w)


class AutogradJacobian:
    """`ScoreJacobian`'s products by torch.func through the module (the check of its closed
    form: same products, slower): Jⁿ (M, D) for heads n ∈ `heads`, the Jacobian at θ_old of
    log π(aⁿ_m|o_m).

    Args:
        theta_old: (D,) the linearisation point; obs: (M, obs_dim); actions: (M, N) int64 or
            (M, N, d) float (Gaussian heads).
        heads: the heads whose log-probabilities J differentiates (None: all N, in order).
    """

    def __init__(
        self,
        policy: HeadPolicy,
        theta_old: Tensor,
        obs: Tensor,
        actions: Tensor,
        heads: Sequence[int] | None = None,
    ) -> None:
        n_heads = policy.n_heads
        self.heads = tuple(range(n_heads)) if heads is None else tuple(heads)
        if not self.heads or any(not 0 <= n < n_heads for n in self.heads):
            raise ValueError(
                f"heads {list(self.heads)} must be a non-empty subset of 0..{n_heads - 1}"
            )
        self.n_samples = obs.shape[0]
        self._index = torch.tensor(self.heads)
        self._theta_old = theta_old.detach()

        def logp_of(th: Tensor) -> Tensor:
            return head_log_probs(policy, th, obs, actions)

        self._logp_of = logp_of
        logp_old, self._vjp = vjp(logp_of, self._theta_old)
        self.logp_old = logp_old.detach()
        """(N, M) log π(aⁿ|o;θ_old) of every head."""

    def jvp(self, x: Tensor) -> Tensor:
        """Jⁿx for the heads: x (D,) → (H, M)."""
        _, jx = jvp(self._logp_of, (self._theta_old,), (x,))
        return jx[self._index].detach()

    def vjp(self, w: Tensor) -> Tensor:
        """Σₙ Jⁿᵀwⁿ (unscaled) for w (H, M) → (D,)."""
        if w.shape != (len(self.heads), self.n_samples):
            raise ValueError(
                f"weights must be {(len(self.heads), self.n_samples)}, got {tuple(w.shape)}"
            )
        full = self.logp_old.new_zeros(self.logp_old.shape)
        full[self._index] = w
        (g,) = self._vjp(full)
        return g.detach()
