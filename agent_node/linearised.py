"""The policy network's first-order structure at θ_old, in closed form.

Every product the ADMM step needs — V = (1/M) Σₙ Jⁿᵀwⁿ, Jⁿx and the Fisher-vector product —
is a Jacobian-vector or vector-Jacobian product of the head parameters η (the logits of
categorical heads; μ and log σ of Gaussian ones, `agent_node.heads`) at the *fixed* point
θ_old, on the *fixed* samples of the iteration. For the SELU MLP of the policies these products
are a few matrix multiplications with the layer inputs and SELU slopes of one forward pass at
θ_old, which `LinearisedMLP` stores once per iteration. Compared with `torch.func.jvp`/`vjp`
through `functional_call` this removes the autograd and functorch overhead of every call (the
results are equal; `tests/agent_node/test_linearised.py` checks them against autograd).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from agent_node.heads import action_scores, fisher_cotangent
from agent_node.policy import HeadPolicy, unflatten

__all__ = [
    "LinearisedMLP",
    "ScoreJacobian",
    "action_scores",
    "fisher_cotangent",
    "selu_slope",
]

SELU_ALPHA = 1.6732632423543772
SELU_SCALE = 1.0507009873554805


def selu_slope(pre: Tensor) -> Tensor:
    """d selu(a) / da elementwise."""
    return torch.where(pre > 0, SELU_SCALE, SELU_SCALE * SELU_ALPHA * torch.exp(pre))


class LinearisedMLP:
    """Head parameters η (M, N, P) of a policy at θ and their first-order products in θ.

    The body (a Linear/SELU stack, output (M, N·P_b)) is linearised layer by layer; the
    state-independent entries of η (the log σ (N, P − P_b) of Gaussian heads, the last
    parameters of θ) enter η as themselves, the same for every sample, so their Jacobian is
    a copy (jvp) or a sum over samples (vjp).

    Args:
        policy: the factored policy whose `body` is Linear, SELU, ..., Linear.
        theta: (D,) the linearisation point θ_old.
        obs: (M, obs_dim) the samples.
    """

    def __init__(self, policy: HeadPolicy, theta: Tensor, obs: Tensor) -> None:
        layers = list(policy.body)
        if not all(isinstance(m, nn.Linear) for m in layers[::2]) or not all(
            isinstance(m, nn.SELU) for m in layers[1::2]
        ):
            raise TypeError("LinearisedMLP needs a Linear, SELU, ..., Linear stack")
        params = unflatten(policy, theta.detach())
        self.weights = [params[f"body.{2 * k}.weight"] for k in range(len(layers) // 2 + 1)]
        self.biases = [params[f"body.{2 * k}.bias"] for k in range(len(layers) // 2 + 1)]
        self.family = policy.family
        self.extra = params[policy.extra_name] if policy.extra_name else None
        """the state-independent entries of η (N, P − P_b), or None."""
        self.n_body = sum(t.numel() for t in self.weights + self.biases)
        """parameters of the body, θ[:n_body]; the extra ones follow."""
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
        self.outputs = policy.shape_params(h, self.extra)
        """η (M, N, P) at θ."""
        self.n_samples = obs.shape[0]

    @property
    def logits(self) -> Tensor:
        """η under its categorical name (the logits (M, N, A) of categorical heads)."""
        return self.outputs

    def jvp(self, v: Tensor) -> Tensor:
        """(∂η/∂θ) v: v (D,) → (M, N, P)."""
        if self.extra is None:
            return self._body_jvp(v).view_as(self.outputs)
        m, n, _ = self.outputs.shape
        body = self._body_jvp(v).view(m, n, -1)
        extra = v[self.n_body :].view_as(self.extra).expand(m, n, -1)
        return torch.cat([body, extra], dim=-1)

    def _body_jvp(self, v: Tensor) -> Tensor:
        """The body's output tangent (M, N·P_b) for v (D,) (its body part)."""
        chunks = self._split(v)
        tangent: Tensor | None = None
        for k, (w, dw, db) in enumerate(zip(self.weights, *chunks, strict=True)):
            out = torch.addmm(db, self.inputs[k], dw.T)
            if tangent is not None:
                out = out + tangent @ w.T
            tangent = out * self.slopes[k] if k < len(self.slopes) else out
        return tangent

    def vjp(self, g: Tensor) -> Tensor:
        """(∂η/∂θ)ᵀ g: g (M, N, P) → (D,), in `policy.parameters()` order."""
        if self.extra is None:
            return self._body_vjp(g)
        split = self.family.body_size
        body = self._body_vjp(g[..., :split])
        return torch.cat([body, g[..., split:].sum(0).reshape(-1)])

    def _body_vjp(self, g: Tensor) -> Tensor:
        """The body parameters' part (n_body,) of the vjp of g (M, N, P_b) on the body output."""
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
        parts = torch.split(v[: self.n_body], sizes)
        dws = [p.view_as(w) for p, w in zip(parts[0::2], self.weights, strict=True)]
        dbs = list(parts[1::2])
        return dws, dbs


class ScoreJacobian:
    """Jⁿ (M, D) for heads n ∈ `heads`: the Jacobian at θ_old of log π(aⁿ_m|o_m), by layers.

    For a layer k with input h_k (M, d_in) and pre-activation z_k = h_k W_kᵀ + b_k, the chain
    rule at the fixed point gives d log π(aⁿ|o) = Σ_k δⁿ_k · (dW_k h_k + db_k), with
    δⁿ_k = ∂ log π(aⁿ|o) / ∂z_k (M, d_out) one backward pass of the body part of the scores
    ∂log π(aⁿ|o)/∂η (`HeadDistribution.score`: onehot(aⁿ) − pⁿ for categorical heads,
    (a − μ)/σ² for Gaussian ones) at θ_old, stored here once per iteration. Jx and Jᵀw then
    cost one matrix product per layer each, where a JVP or VJP through the network costs two
    (the tangent or cotangent also crosses every layer). Memory: |heads| · M · (sum of layer
    widths) floats.

    State-independent entries of η (the log σ of Gaussian heads) are their own parameters:
    the row of Jⁿ on head n's log σ is its score ((a − μ)/σ)² − 1 (stored, (H, M, P − P_b)),
    zero on the other heads' log σ.

    Args:
        lin: the network linearised at θ_old on the iteration's samples.
        actions: (M, N) int64 sampled actions of categorical heads, (M, N, d) of Gaussian ones.
        heads: the heads whose log-probabilities J differentiates (None: all N, in order).
    """

    def __init__(
        self, lin: LinearisedMLP, actions: Tensor, heads: Sequence[int] | None = None
    ) -> None:
        n_samples, n_heads, _ = lin.outputs.shape
        family = lin.family
        n_actions = family.body_size
        self.heads = tuple(range(n_heads)) if heads is None else tuple(heads)
        if not self.heads or any(not 0 <= n < n_heads for n in self.heads):
            raise ValueError(
                f"heads {list(self.heads)} must be a non-empty subset of 0..{n_heads - 1}"
            )
        shape = family.action_shape(n_samples, n_heads)
        if actions.shape != shape:
            raise ValueError(f"actions must be {shape}, got {tuple(actions.shape)}")
        self.lin, self.n_samples = lin, n_samples
        index = torch.tensor(self.heads)
        scores = family.score(lin.outputs[:, index], actions[:, index])  # (M, H, P)
        self._index = index
        self.extra_scores: Tensor | None = None
        """(H, M, P − P_b) the scores of the heads' state-independent entries, or None."""
        if family.extra_size:
            self.extra_scores = scores[..., n_actions:].transpose(0, 1).contiguous()
            scores = scores[..., :n_actions]
        # the η-space score of head heads[h] for sample m, placed in its own block
        upstream = lin.outputs.new_zeros(len(self.heads), n_samples, n_heads, n_actions)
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
        if self.extra_scores is not None:
            x_extra = x[self.lin.n_body :].view_as(self.lin.extra)[self._index]  # (H, P − P_b)
            out = out + torch.einsum("hmp,hp->hm", self.extra_scores, x_extra)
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
        if self.extra_scores is not None:
            grad = torch.zeros_like(self.lin.extra)
            grad.index_add_(0, self._index, torch.einsum("hm,hmp->hp", w, self.extra_scores))
            parts.append(grad.reshape(-1))
        return torch.cat(parts)
