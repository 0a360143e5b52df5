"""The policy network's first-order structure at θ_old, in closed form.

Every product the ADMM step needs — V = (1/M) Σₙ Jⁿᵀwⁿ, Jⁿx and the Fisher-vector product —
is a Jacobian-vector or vector-Jacobian product of the logits at the *fixed* point θ_old, on the
*fixed* samples of the iteration. For the SELU MLP of `FactoredPolicy` these products are a few
matrix multiplications with the layer inputs and SELU slopes of one forward pass at θ_old, which
`LinearisedMLP` stores once per iteration. Compared with `torch.func.jvp`/`vjp` through
`functional_call` this removes the autograd and functorch overhead of every call (the results
are equal; `tests/agent_node/test_linearised.py` checks them against autograd).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from agent_node.policy import FactoredPolicy, unflatten

SELU_ALPHA = 1.6732632423543772
SELU_SCALE = 1.0507009873554805


def selu_slope(pre: Tensor) -> Tensor:
    """d selu(a) / da elementwise."""
    return torch.where(pre > 0, SELU_SCALE, SELU_SCALE * SELU_ALPHA * torch.exp(pre))


class LinearisedMLP:
    """Logits (M, N·A) of a Linear/SELU stack at θ and their first-order products.

    Args:
        policy: the factored policy whose `body` is Linear, SELU, ..., Linear.
        theta: (D,) the linearisation point θ_old.
        obs: (M, obs_dim) the samples.
    """

    def __init__(self, policy: FactoredPolicy, theta: Tensor, obs: Tensor) -> None:
        layers = list(policy.body)
        if not all(isinstance(m, nn.Linear) for m in layers[::2]) or not all(
            isinstance(m, nn.SELU) for m in layers[1::2]
        ):
            raise TypeError("LinearisedMLP needs a Linear, SELU, ..., Linear stack")
        params = unflatten(policy, theta.detach())
        self.weights = [params[f"body.{2 * k}.weight"] for k in range(len(layers) // 2 + 1)]
        self.biases = [params[f"body.{2 * k}.bias"] for k in range(len(layers) // 2 + 1)]
        self.inputs: list[Tensor] = []
        self.slopes: list[Tensor] = []
        h = obs
        with torch.no_grad():
            for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                self.inputs.append(h)
                pre = torch.addmm(b, h, w.T)
                if k < len(self.weights) - 1:
                    self.slopes.append(selu_slope(pre))
                    h = torch.selu(pre)
                else:
                    h = pre
        self.logits = h.view(obs.shape[0], policy.n_heads, policy.n_actions)
        self.n_samples = obs.shape[0]

    def jvp(self, v: Tensor) -> Tensor:
        """(∂logits/∂θ) v: v (D,) → (M, N, A)."""
        chunks = self._split(v)
        tangent: Tensor | None = None
        for k, (w, dw, db) in enumerate(zip(self.weights, *chunks, strict=True)):
            out = torch.addmm(db, self.inputs[k], dw.T)
            if tangent is not None:
                out = out + tangent @ w.T
            tangent = out * self.slopes[k] if k < len(self.slopes) else out
        return tangent.view_as(self.logits)

    def vjp(self, g: Tensor) -> Tensor:
        """(∂logits/∂θ)ᵀ g: g (M, N, A) → (D,), in `policy.parameters()` order."""
        upstream = g.reshape(self.n_samples, -1)
        grads: list[Tensor] = []
        for k in range(len(self.weights) - 1, -1, -1):
            if k < len(self.slopes):
                upstream = upstream * self.slopes[k]
            grads += [upstream.sum(0), (upstream.T @ self.inputs[k]).reshape(-1)]
            if k > 0:
                upstream = upstream @ self.weights[k]
        # built from the last layer back: reverse to weight, bias, weight, bias, ... order
        ordered = []
        for bias, weight in zip(grads[0::2][::-1], grads[1::2][::-1], strict=True):
            ordered += [weight, bias]
        return torch.cat(ordered)

    def _split(self, v: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        sizes = []
        for w, b in zip(self.weights, self.biases, strict=True):
            sizes += [w.numel(), b.numel()]
        parts = torch.split(v, sizes)
        dws = [p.view_as(w) for p, w in zip(parts[0::2], self.weights, strict=True)]
        dbs = list(parts[1::2])
        return dws, dbs


def score_weights(logits: Tensor, actions: Tensor, w: Tensor) -> Tensor:
    """The logit-space cotangent of Σₙ Σ_m wⁿ_m log π(aⁿ_m|o_m): wⁿ_m (onehot(aⁿ_m) − pₘₙ).

    logits (M, N, A), actions (M, N), w (N, M) → (M, N, A).
    """
    probs = torch.softmax(logits, dim=-1)
    onehot = torch.zeros_like(probs).scatter_(-1, actions.unsqueeze(-1), 1.0)
    return w.T.unsqueeze(-1) * (onehot - probs)


def fisher_cotangent(probs: Tensor, u: Tensor) -> Tensor:
    """(diag p − ppᵀ) u per sample and head: the categorical Fisher in logit space."""
    return probs * (u - (probs * u).sum(dim=-1, keepdim=True))
