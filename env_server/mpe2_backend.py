"""Batched backend that steps B PettingZoo environments (mpe2's code) one by one."""

from __future__ import annotations

from typing import Any

import numpy as np

from env_server import render as _render  # noqa: F401  (sets SDL_VIDEODRIVER before pygame)
from env_server.factory import make_env


def world_snapshot(world: Any) -> dict[str, np.ndarray]:
    """Positions, velocities (and treasure state) of one mpe2 world, as float64/int arrays.

    Keys: ``agent_pos``/``agent_vel`` (N, 2), ``landmark_pos`` (L, 2); for treasure worlds
    also ``holding`` (H,) with -1 for nothing, ``landmark_type`` (L,) and ``alive`` (L,).
    """
    snap = {
        "agent_pos": np.array([a.state.p_pos for a in world.agents], dtype=np.float64),
        "agent_vel": np.array([a.state.p_vel for a in world.agents], dtype=np.float64),
        "landmark_pos": np.array([lm.state.p_pos for lm in world.landmarks], dtype=np.float64),
    }
    if hasattr(world, "num_collectors"):
        hunters = [a for a in world.agents if a.collector]
        snap["holding"] = np.array([-1 if h.holding is None else h.holding for h in hunters])
        snap["landmark_type"] = np.array([lm.type for lm in world.landmarks])
        snap["alive"] = np.array([lm.alive for lm in world.landmarks])
    return snap


class Mpe2Backend:
    """B copies of :func:`env_server.make_env`, each stepped through PettingZoo's API."""

    def __init__(self, task: str, n_envs: int, **env_kwargs: Any) -> None:
        env_kwargs = {**env_kwargs, "render_mode": "rgb_array"}
        self.envs = [make_env(task, **env_kwargs) for _ in range(n_envs)]
        self.agent_names: list[str] = list(self.envs[0].possible_agents)
        self.obs_dims = [int(self.envs[0].observation_space(a).shape[0]) for a in self.agent_names]
        self.n_actions = [int(self.envs[0].action_space(a).n) for a in self.agent_names]
        self.max_cycles = int(self.envs[0].unwrapped.max_cycles)
        self.n_envs = n_envs
        self._obs = [np.zeros((n_envs, d), dtype=np.float32) for d in self.obs_dims]

    def _store_obs(self, b: int, obs: dict[str, np.ndarray]) -> None:
        for q, name in enumerate(self.agent_names):
            self._obs[q][b] = obs[name]

    def reset(self, indices: np.ndarray, seeds: list[int] | None) -> None:
        """Reset copies ``indices``; ``seeds`` (one per index) reseeds them, None continues."""
        for i, b in enumerate(indices):
            seed = None if seeds is None else int(seeds[i])
            obs, _ = self.envs[b].reset(seed=seed)
            self._store_obs(int(b), obs)

    def observe(self) -> list[np.ndarray]:
        """Current observations, per agent a (B, obs_dim) float32 array (copies)."""
        return [o.copy() for o in self._obs]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step every copy; return rewards (B, N), terminated (B,), truncated (B,)."""
        n_envs, n_agents = self.n_envs, len(self.agent_names)
        rewards = np.zeros((n_envs, n_agents), dtype=np.float32)
        terminated = np.zeros(n_envs, dtype=bool)
        truncated = np.zeros(n_envs, dtype=bool)
        for b, env in enumerate(self.envs):
            act = {name: int(actions[b, q]) for q, name in enumerate(self.agent_names)}
            obs, rew, term, trunc, _ = env.step(act)
            self._store_obs(b, obs)
            rewards[b] = [rew[name] for name in self.agent_names]
            terminated[b] = any(term.values())
            truncated[b] = any(trunc.values()) and not terminated[b]
        return rewards, terminated, truncated

    def snapshot(self) -> dict[str, np.ndarray]:
        """World state of every copy stacked along a leading batch axis."""
        snaps = [world_snapshot(env.unwrapped.world) for env in self.envs]
        return {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}

    def render_rgb(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 picture of copy ``index`` drawn by mpe2's renderer."""
        return np.ascontiguousarray(self.envs[index].render(), dtype=np.uint8)

    def close(self) -> None:
        """Close every copy."""
        for env in self.envs:
            env.close()
