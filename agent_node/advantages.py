"""Generalised advantage estimation from one agent's private rewards (paper eq. 15) and the
team-consistent advantage scaling (docs/algorithm.md, "Common advantage scale").

Samples are laid out (T, B): T steps of B episodes in lockstep. The flat sample index used
everywhere else is m = t·B + b (`flatten_time_major`), identical on every agent.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    ends: Tensor,
    gamma: float,
    lam: float,
) -> tuple[Tensor, Tensor]:
    """Â_t = Σ_l (γλ)^l δ_{t+l} with δ_t = r_t + γ(1 − term_t)V(o_{t+1}) − V(o_t) (eq. 15).

    The trace is cut where an episode ends (`ends`): at a termination V(o_{t+1}) is dropped,
    at a truncation (time limit or the end of the sampled window) it bootstraps from the
    critic's value of the observation actually reached.

    Args:
        rewards, values, next_values: (T, B) r_t, V(o_t), V(o_{t+1}) (o_{t+1} before any reset).
        terminated: (T, B) bool, the episode ended in a terminal state at step t.
        ends: (T, B) bool, the episode ended at step t (terminated or truncated); the last row
            is treated as an end whatever it holds.
        gamma: discount γ; lam: GAE λ.
    Returns:
        advantages (T, B) and value targets Â + V (T, B).
    """
    if not (rewards.shape == values.shape == next_values.shape == terminated.shape == ends.shape):
        raise ValueError(
            "rewards, values, next_values, terminated and ends must share shape (T, B)"
        )
    not_term = 1.0 - terminated.to(rewards.dtype)
    not_end = 1.0 - ends.to(rewards.dtype)
    deltas = rewards + gamma * not_term * next_values - values
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        carry = not_end[t] if t < rewards.shape[0] - 1 else torch.zeros_like(running)
        running = deltas[t] + gamma * lam * carry * running
        adv[t] = running
    return adv, adv + values


def flatten_time_major(x: Tensor) -> Tensor:
    """(T, B, ...) → (T·B, ...) with sample index m = t·B + b."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def centre(adv: Tensor) -> tuple[Tensor, float]:
    """Subtract the agent's own mean. adv (M,) → (centred (M,), Σ centred²)."""
    centred = adv - adv.mean()
    return centred, float((centred * centred).sum())


def common_scale(total_sum_squares: float, n_values: int, eps: float = 1e-8) -> float:
    """Pooled standard deviation over all agents' centred advantages.

    One factor for every agent keeps Σ_q Âᵠ proportional to the team advantage (eq. 23);
    dividing each agent by its own std would re-weight the agents.

    Args:
        total_sum_squares: Σ_q Σ_m (Âᵠ_m − mean_q)², e.g. from the secure sum
            (`agent_node.secure_sum`).
        n_values: N·M, the number of advantages pooled.
    """
    if n_values < 1 or total_sum_squares < 0 or not math.isfinite(total_sum_squares):
        raise ValueError(f"bad pooled statistics: sum={total_sum_squares}, n={n_values}")
    return math.sqrt(total_sum_squares / n_values) + eps
