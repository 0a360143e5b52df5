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

from collections.abc import Sequence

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
        self.logits = policy.shape_logits(h)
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


def action_scores(logits: Tensor, actions: Tensor) -> Tensor:
    """∂ log π(aⁿ_m|o_m) / ∂logits_mn = onehot(aⁿ_m) − pₘₙ: logits (M, N, A), actions (M, N) →
    (M, N, A). ``LinearisedMLP.vjp(w.T[..., None] * scores)`` is Σₙ Jⁿᵀwⁿ in one backward pass."""
    probs = torch.softmax(logits, dim=-1)
    return torch.zeros_like(probs).scatter_(-1, actions.unsqueeze(-1), 1.0) - probs


def fisher_cotangent(probs: Tensor, u: Tensor) -> Tensor:
    """(diag p − ppᵀ) u per sample and head: the categorical Fisher in logit space."""
    return probs * (u - (probs * u).sum(dim=-1, keepdim=True))


class ScoreJacobian:
    """Jⁿ (M, D) for heads n ∈ `heads`: the Jacobian at θ_old of log π(aⁿ_m|o_m), by layers.

    For a layer k with input h_k (M, d_in) and pre-activation z_k = h_k W_kᵀ + b_k, the chain
    rule at the fixed point gives d log π(aⁿ|o) = Σ_k δⁿ_k · (dW_k h_k + db_k), with
    δⁿ_k = ∂ log π(aⁿ|o) / ∂z_k (M, d_out) one backward pass of the scores (onehot(aⁿ) − pⁿ)
    at θ_old, stored here once per iteration. Jx and Jᵀw then cost one matrix product per layer
    each, where a JVP or VJP through the network costs two (the tangent or cotangent also
    crosses every layer). Memory: |heads| · M · (sum of layer widths) floats.

    Args:
        lin: the network linearised at θ_old on the iteration's samples.
        actions: (M, N) int64 sampled actions.
        heads: the heads whose log-probabilities J differentiates (None: all N, in order).
    """

    def __init__(
        self, lin: LinearisedMLP, actions: Tensor, heads: Sequence[int] | None = None
    ) -> None:
        n_samples, n_heads, n_actions = lin.logits.shape
        self.heads = tuple(range(n_heads)) if heads is None else tuple(heads)
        if not self.heads or any(not 0 <= n < n_heads for n in self.heads):
            raise ValueError(
                f"heads {list(self.heads)} must be a non-empty subset of 0..{n_heads - 1}"
            )
        if actions.shape != (n_samples, n_heads):
            raise ValueError(f"actions must be {(n_samples, n_heads)}, got {tuple(actions.shape)}")
        self.lin, self.n_samples = lin, n_samples
        index = torch.tensor(self.heads)
        scores = action_scores(lin.logits[:, index], actions[:, index])  # (M, H, A)
        # the logit-space score of head heads[h] for sample m, placed in its own block
        upstream = lin.logits.new_zeros(len(self.heads), n_samples, n_heads, n_actions)
        for h, n in enumerate(self.heads):
            upstream[h, :, n] = scores[:, h]
        upstream = upstream.view(len(self.heads), n_samples, n_heads * n_actions)
        deltas: list[Tensor] = []
        for k in range(len(lin.weights) - 1, -1, -1):
            if k < len(lin.slopes):
                upstream = upstream * lin.slopes[k]
            deltas.append(upstream)
            if k > 0:
                upstream = upstream @ lin.weights[k]
        self.deltas = deltas[::-1]
        """per layer k, δ_k (H, M, d_out_k)."""

    def jvp(self, x: Tensor) -> Tensor:
        """Jⁿx for the heads: x (D,) → (H, M)."""
        dws, dbs = self.lin._split(x)
        out: Tensor | None = None
        for h_in, dw, db, delta in zip(self.lin.inputs, dws, dbs, self.deltas, strict=True):
            if len(self.heads) == 1:
                # δ·(dW h + db) = rowsum(h ⊙ δ dW) or rowsum(δ ⊙ h dWᵀ), whichever is narrower
                d = delta[0]
                wide = (h_in * (d @ dw)) if h_in.shape[1] <= d.shape[1] else (d * (h_in @ dw.T))
                part = (wide.sum(1) + d @ db).unsqueeze(0)
            else:
                part = torch.einsum("md,hmd->hm", torch.addmm(db, h_in, dw.T), delta)
            out = part if out is None else out + part
        return out

    def vjp(self, w: Tensor) -> Tensor:
        """Σₙ Jⁿᵀwⁿ (unscaled) for w (H, M) → (D,), in `policy.parameters()` order."""
        if w.shape != (len(self.heads), self.n_samples):
            raise ValueError(
                f"weights must be {(len(self.heads), self.n_samples)}, got {tuple(w.shape)}"
            )
        parts: list[Tensor] = []
        for h_in, delta in zip(self.lin.inputs, self.deltas, strict=True):
            if len(self.heads) == 1:
                # Σ_m w_m δ_m h_mᵀ, weighting the narrower of δ and h
                d, w0 = delta[0], w[0]
                if h_in.shape[1] <= d.shape[1]:
                    grad = d.T @ (h_in * w0.unsqueeze(1))
                else:
                    grad = (d * w0.unsqueeze(1)).T @ h_in
                parts += [grad.reshape(-1), d.T @ w0]
            else:
                u = torch.einsum("hm,hmd->md", w, delta)
                parts += [(u.T @ h_in).reshape(-1), u.sum(0)]
        return torch.cat(parts)
