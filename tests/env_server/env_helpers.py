"""Shared helpers of the env_server tests: independent reward formulas and scripted policies.

The reward functions here are written from the task definitions (the paper's section VI-A,
docs/environments.md) using only world state, not from env_server's code.
"""

from __future__ import annotations

import numpy as np

# Direction of each action {stay, left, right, down, up}.
MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=float)


def nav_paper_rewards(agent_pos: np.ndarray, landmark_pos: np.ndarray, radius: float) -> list:
    """Navigation, paper mode: agent 0 covers, everyone pays 1 per agent it touches."""
    n = len(agent_pos)
    coverage = 0.0
    for lm in landmark_pos:
        coverage -= min(float(np.hypot(*(p - lm))) for p in agent_pos)
    rewards = []
    for i in range(n):
        hits = sum(
            1 for j in range(n) if j != i and np.hypot(*(agent_pos[i] - agent_pos[j])) < 2 * radius
        )
        rewards.append(-float(hits) + (coverage if i == 0 else 0.0))
    return rewards


def treasure_events(before: dict, after: dict) -> tuple[int, int]:
    """(pickups, deposits) of one step, from holdings and treasure liveness before/after.

    A pickup kills a live treasure. A hunter that held something and holds nothing after
    deposited; a hunter that picked up this step and holds nothing after deposited too.
    """
    pickups = int(np.sum(before["alive"] & ~after["alive"]))
    h0, h1 = before["holding"], after["holding"]
    kept = int(np.sum((h0 < 0) & (h1 >= 0)))
    deposits = int(np.sum((h0 >= 0) & (h1 < 0))) + pickups - kept
    return pickups, deposits


def treasure_paper_rewards(before: dict, after: dict, hunter_radius: float) -> list:
    """Treasure, paper mode: banks get 5 per event minus 0.1 x hunters' distances."""
    pickups, deposits = treasure_events(before, after)
    pos = after["agent_pos"]
    holding = after["holding"]
    n_h = len(holding)
    shaping = 0.0
    hunter_rewards = []
    for h in range(n_h):
        if holding[h] >= 0:
            shaping += float(np.hypot(*(pos[n_h + holding[h]] - pos[h])))
        else:
            live = [t for t, a in zip(after["landmark_pos"], after["alive"], strict=True) if a]
            if live:
                shaping += min(float(np.hypot(*(t - pos[h]))) for t in live)
        hits = sum(
            1 for o in range(n_h) if o != h and np.hypot(*(pos[h] - pos[o])) < 2 * hunter_radius
        )
        hunter_rewards.append(-5.0 * hits)
    n_banks = len(pos) - n_h
    bank = 5.0 * pickups + 5.0 * deposits - 0.1 * shaping
    return hunter_rewards + [bank] * n_banks


def world_state(world) -> dict:
    """Snapshot of an mpe2 world (positions, holdings, liveness) for the formulas above."""
    snap = {
        "agent_pos": np.array([a.state.p_pos for a in world.agents], dtype=float),
        "agent_vel": np.array([a.state.p_vel for a in world.agents], dtype=float),
        "landmark_pos": np.array([lm.state.p_pos for lm in world.landmarks], dtype=float),
    }
    if hasattr(world, "num_collectors"):
        hunters = [a for a in world.agents if a.collector]
        snap["holding"] = np.array([-1 if a.holding is None else a.holding for a in hunters])
        snap["alive"] = np.array([lm.alive for lm in world.landmarks])
        snap["landmark_type"] = np.array([lm.type for lm in world.landmarks])
    return snap


def toward(src: np.ndarray, dst: np.ndarray) -> int:
    """The action moving from ``src`` most directly toward ``dst``."""
    return int(np.argmax(MOVES[1:] @ (dst - src))) + 1


def greedy_nav_actions(snap: dict, rng: np.random.Generator, eps: float = 0.2) -> np.ndarray:
    """(B, N) actions: every agent heads for landmark 0 (forcing collisions), some random."""
    pos, lms = snap["agent_pos"], snap["landmark_pos"]
    acts = np.array([[toward(p, lm[0]) for p in ps] for ps, lm in zip(pos, lms, strict=True)])
    noise = rng.random(acts.shape) < eps
    return np.where(noise, rng.integers(0, 5, acts.shape), acts)


def greedy_treasure_actions(snap: dict, rng: np.random.Generator, eps: float = 0.2) -> np.ndarray:
    """(B, N) actions: hunters seek a live treasure or their bank, banks seek hunters."""
    out = []
    for b in range(len(snap["agent_pos"])):
        pos = snap["agent_pos"][b]
        holding = snap["holding"][b]
        n_h = len(holding)
        live = snap["landmark_pos"][b][snap["alive"][b]]
        acts = []
        for h in range(n_h):
            if holding[h] >= 0:
                target = pos[n_h + holding[h]]
            elif len(live):
                target = live[np.argmin(np.hypot(*(live - pos[h]).T))]
            else:
                target = pos[h]
            acts.append(toward(pos[h], target))
        acts += [toward(p, pos[:n_h].mean(axis=0)) for p in pos[n_h:]]
        out.append(acts)
    acts = np.array(out)
    noise = rng.random(acts.shape) < eps
    return np.where(noise, rng.integers(0, 5, acts.shape), acts)
