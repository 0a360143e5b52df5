"""The uniform-random joint policy's team return: the reference line of every learning curve."""

from __future__ import annotations

import time

import numpy as np

from env_server.batched import open_env
from run_contract.config import RunConfig


def random_team_returns(cfg: RunConfig) -> list[tuple[float, float]]:
    """Per iteration of `cfg`: (mean team return over its B episodes, seconds since the start).

    Every agent draws its action uniformly from its own action set (or its box), from one
    generator seeded
    by the run seed; the env is reset at every iteration with the run's reset seeds, as the
    learners' rollouts are, so the result is deterministic per task, size and seed.
    """
    env = open_env(cfg)
    rng = np.random.default_rng(cfg.seed)
    counts = np.array(env.n_actions)
    if env.box is not None:  # (N, d) bounds of the agents' boxes
        low = np.array([a.low for a in env.action_spaces], dtype=np.float64)
        high = np.array([a.high for a in env.action_spaces], dtype=np.float64)
    out, start = [], time.perf_counter()
    try:
        for k in range(cfg.iterations):
            env.reset(seed=cfg.reset_seed(k))
            totals = np.zeros(cfg.episodes)
            for _ in range(cfg.steps):
                # column n below agent n's own count (with equal counts the stream is that of
                # one scalar bound, as the random rows committed before had it)
                if env.box is None:
                    actions = rng.integers(0, counts, size=(cfg.episodes, env.n_agents))
                else:
                    actions = rng.uniform(low, high, size=(cfg.episodes, *low.shape))
                totals += env.step(actions).rewards.sum(1)
            out.append((float(totals.mean()), time.perf_counter() - start))
    finally:
        env.close()
    return out
