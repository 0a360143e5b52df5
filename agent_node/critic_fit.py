"""One minibatch step of the critic fit without autograd's and torch.optim's bookkeeping.

The critic (`policy.Critic`) is fitted by Adam on ½·mean((V(o) − target)²) over minibatches of
64 samples, about 470 steps per agent and iteration at the paper's 10k samples. On such small
batches much of a step's time is bookkeeping, not arithmetic: building and walking the
autograd graph, and the Python around `Adam.step`. Without it the fit is 1.5–1.7× faster
(`benchmarks/bench_critic.py`). These functions run the same kernels in the same order, with
gradients off, so the fitted critic and the optimizer's state are bit-identical to
`loss.backward(); optimizer.step()` (tests/agent_node/test_critic_fit.py checks this against
both, so a torch release that changed either would fail there, not drift silently).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

SELU_ALPHA = 1.6732632423543772848170429916717
"""α of SELU (torch's constant), for its backward kernel."""
SELU_SCALE = 1.0507009873554804934193349852946
"""λ of SELU (torch's constant)."""


def linear_layers(body: nn.Sequential) -> list[nn.Linear]:
    """The Linear layers of an `mlp` body: Linear, (SELU, Linear)*. Raises TypeError for any
    other structure, which `value_loss_and_grads` would differentiate wrongly."""
    layers = list(body)
    kinds = [type(m) for m in layers]
    expected = [nn.Linear] + [nn.SELU, nn.Linear] * ((len(layers) - 1) // 2)
    if kinds != expected or layers[-1].out_features != 1:
        raise TypeError(f"need Linear, (SELU, Linear)* ending in one output, got {kinds}")
    if any(m.bias is None for m in layers if isinstance(m, nn.Linear)):
        raise TypeError("need every Linear layer with a bias")
    return [m for m in layers if isinstance(m, nn.Linear)]


def value_loss_and_grads(
    layers: Sequence[nn.Linear], obs: Tensor, targets: Tensor
) -> tuple[Tensor, list[Tensor]]:
    """Loss ½·mean((V(o) − y)²) of the MLP V = L_k ∘ SELU ∘ … ∘ L_1 and its gradient.

    layers: the k Linear layers (`linear_layers`), the last with one output; obs: (M, d);
    targets: (M,). Returns the loss (scalar) and the gradients [∂W_1, ∂b_1, …, ∂W_k, ∂b_k],
    each shaped as its parameter. Computed with autograd's own backward formulas
    (addmm, SELU's elu_backward, mean, pow) in autograd's order; call it under no_grad.
    Raises ValueError for other shapes, or for obs, targets and layers of different dtypes."""
    if obs.dim() != 2 or targets.shape != obs.shape[:1]:
        raise ValueError(
            f"need obs (M, d) and targets (M,), got {tuple(obs.shape)}, {tuple(targets.shape)}"
        )
    dtypes = {obs.dtype, targets.dtype} | {
        t.dtype for layer in layers for t in (layer.weight, layer.bias)
    }
    if len(dtypes) != 1:
        raise ValueError(
            f"obs, targets and the layers must share one dtype, got {sorted(map(str, dtypes))}"
        )
    inputs, pre = [obs], []
    h = obs
    for i, layer in enumerate(layers):
        z = torch.addmm(layer.bias, h, layer.weight.t())
        if i < len(layers) - 1:
            pre.append(z)
            h = torch.selu(z)
            inputs.append(h)
        else:
            h = z
    diff = h.squeeze(-1) - targets
    loss = 0.5 * diff.pow(2).mean()
    m = diff.shape[0]
    # d loss / d V: the backward of 0.5 · mean(·) · pow(2), as autograd chains it
    g = (diff.new_full((), 0.5).expand(m) / m * (2.0 * diff)).unsqueeze(-1)
    grads: list[Tensor] = []
    for i in range(len(layers) - 1, -1, -1):
        # addmm's backward for its column-major weight Wᵀ: ∂W = gᵀh, ∂b = Σ_rows g, ∂h = gW
        grads += [g.sum(0), g.t().mm(inputs[i])]
        if i > 0:
            g = torch.ops.aten.elu_backward(
                g.mm(layers[i].weight), SELU_ALPHA, SELU_SCALE, 1.0, False, pre[i - 1]
            )
    grads.reverse()
    return loss, grads


@torch.no_grad()
def adam_step(
    optimizer: torch.optim.Adam, params: Sequence[Tensor], grads: Sequence[Tensor]
) -> None:
    """`optimizer.step()` for these gradients (torch.optim.Adam's default single-tensor update,
    as _foreach ops), on the optimizer's own state, so its state_dict (checkpoints) is the
    same. params: the optimizer's one parameter group, in order; grads: shaped as them.
    Raises ValueError, before changing anything, for the options it does not implement
    (amsgrad, weight decay, tensor-valued lr or betas, ...) and for an incomplete state."""
    group = optimizer.param_groups[0]
    if (
        len(optimizer.param_groups) != 1
        or len(group["params"]) != len(params)
        or any(a is not b for a, b in zip(group["params"], params, strict=True))
    ):
        raise ValueError("adam_step needs the optimizer's one parameter group, in order")
    if len(grads) != len(params) or any(
        g.shape != p.shape for g, p in zip(grads, params, strict=False)
    ):
        raise ValueError("adam_step needs one gradient shaped as each parameter")
    for name, default in (("amsgrad", False), ("weight_decay", 0), ("maximize", False)):
        if group[name] != default:
            raise ValueError(f"adam_step implements Adam with {name}={default} only")
    for name in ("capturable", "differentiable", "fused"):
        if group.get(name):
            raise ValueError(f"adam_step does not implement Adam's {name} mode")
    lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
    if not all(isinstance(v, float | int) for v in (lr, beta1, beta2, eps)):
        raise ValueError("adam_step needs lr, betas and eps as numbers, not tensors")
    states = [optimizer.state[p] for p in params]
    if any(state and set(state) != ADAM_STATE for state in states):
        raise ValueError(f"adam_step needs each parameter's state to hold {sorted(ADAM_STATE)}")
    for p, state in zip(params, states, strict=True):
        if not state:  # Adam's lazy initialisation
            state["step"] = torch.tensor(0.0, dtype=_step_dtype())
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
    steps = [s["step"] for s in states]
    exp_avg = [s["exp_avg"] for s in states]
    exp_avg_sq = [s["exp_avg_sq"] for s in states]
    torch._foreach_add_(steps, 1)
    torch._foreach_lerp_(exp_avg, grads, 1 - beta1)
    torch._foreach_mul_(exp_avg_sq, beta2)
    torch._foreach_addcmul_(exp_avg_sq, grads, grads, value=1 - beta2)
    # each parameter's own step count, as torch's per-parameter loop uses it
    counts = [s.item() for s in steps]
    denom = torch._foreach_sqrt(exp_avg_sq)
    torch._foreach_div_(denom, [(1 - beta2**k) ** 0.5 for k in counts])
    torch._foreach_add_(denom, eps)
    torch._foreach_addcdiv_(params, exp_avg, denom, [-(lr / (1 - beta1**k)) for k in counts])


ADAM_STATE = {"step", "exp_avg", "exp_avg_sq"}
"""the state torch.optim.Adam keeps per parameter without amsgrad."""


def _step_dtype() -> torch.dtype:
    """The dtype torch.optim gives Adam's step counter: float64 if that is the default dtype,
    else float32."""
    return torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32
