"""GAE against a hand-unrolled reference; the common advantage scale."""

from __future__ import annotations

import pytest
import torch

from agent_node.advantages import centre, common_scale, flatten_time_major, gae


def unrolled_gae(rewards, values, next_values, terminated, ends, gamma, lam):
    """Â_t = Σ_l (γλ)^l δ_{t+l}, summed explicitly up to the step where the episode ends."""
    t_len, b_len = rewards.shape
    out = torch.zeros(t_len, b_len)
    for b in range(b_len):
        for t in range(t_len):
            total, discount, k = 0.0, 1.0, t
            while True:
                bootstrap = 0.0 if terminated[k, b] else gamma * next_values[k, b]
                delta = rewards[k, b] + bootstrap - values[k, b]
                total += discount * delta
                if ends[k, b] or k == t_len - 1:
                    break
                discount *= gamma * lam
                k += 1
            out[t, b] = total
    return out


def test_gae_equals_unrolled_reference_with_truncation_and_termination():
    gen = torch.Generator().manual_seed(0)
    t_len, b_len = 7, 3
    rewards = torch.randn(t_len, b_len, generator=gen)
    values = torch.randn(t_len, b_len, generator=gen)
    next_values = torch.randn(t_len, b_len, generator=gen)
    terminated = torch.zeros(t_len, b_len, dtype=torch.bool)
    ends = torch.zeros(t_len, b_len, dtype=torch.bool)
    ends[2, 0] = True  # copy 0: truncated (time limit) at t=2, then a new episode
    terminated[4, 1] = ends[4, 1] = True  # copy 1: terminal state at t=4
    # copy 2 runs to the end of the window: truncated by the sampling horizon
    gamma, lam = 0.9, 0.8
    adv, targets = gae(rewards, values, next_values, terminated, ends, gamma, lam)
    ref = unrolled_gae(rewards, values, next_values, terminated, ends, gamma, lam)
    assert torch.allclose(adv, ref, atol=1e-12)
    assert torch.allclose(targets, ref + values, atol=1e-12)
    # a truncation bootstraps from V(o_{t+1}); a termination does not
    assert adv[2, 0] == pytest.approx(
        float(rewards[2, 0] + gamma * next_values[2, 0] - values[2, 0])
    )
    assert adv[4, 1] == pytest.approx(float(rewards[4, 1] - values[4, 1]))


def test_gae_rejects_mismatched_shapes():
    x = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="share shape"):
        gae(x, x, torch.zeros(3, 3), x.bool(), x.bool(), 0.9, 0.9)


def test_flatten_time_major_order():
    x = torch.arange(6).view(3, 2)  # (T, B)
    flat = flatten_time_major(x)
    assert flat.tolist() == [0, 1, 2, 3, 4, 5]
    t, b = 2, 1
    assert flat[t * 2 + b] == x[t, b]


def test_common_scale_is_the_pooled_std_of_centred_advantages():
    gen = torch.Generator().manual_seed(1)
    advs = [torch.randn(50, generator=gen) * s + m for s, m in ((1.0, 3.0), (5.0, -1.0), (0.1, 0))]
    parts = [centre(a) for a in advs]
    for (c, ss), a in zip(parts, advs, strict=True):
        assert abs(float(c.mean())) < 1e-12 and ss == pytest.approx(
            float(((a - a.mean()) ** 2).sum())
        )
    scale = common_scale(sum(ss for _, ss in parts), 150, eps=0.0)
    pooled = torch.cat([c for c, _ in parts])
    assert scale == pytest.approx(float(pooled.pow(2).mean().sqrt()))
    with pytest.raises(ValueError):
        common_scale(float("nan"), 10)
