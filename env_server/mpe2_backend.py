"""Batched backend that steps B PettingZoo environments (mpe2's code) one by one."""

from __future__ import annotations

from typing import Any

import numpy as np

from env_server import render as _render  # noqa: F401  (sets SDL_VIDEODRIVER before pygame)
from env_server.factory import make_env
from env_server.parallel_backend import ParallelEnvBackend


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


class Mpe2Backend(ParallelEnvBackend):
    """B copies of :func:`env_server.make_env`, each stepped through PettingZoo's API, with
    mpe2's world state and renderer."""

    def __init__(self, task: str, n_envs: int, **env_kwargs: Any) -> None:
        env_kwargs = {**env_kwargs, "render_mode": "rgb_array"}
        super().__init__(lambda: make_env(task, **env_kwargs), n_envs)
        self.max_cycles = int(self.envs[0].unwrapped.max_cycles)

    def snapshot(self) -> dict[str, np.ndarray]:
        """World state of every copy stacked along a leading batch axis."""
        snaps = [world_snapshot(env.unwrapped.world) for env in self.envs]
        return {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}

    def render_rgb(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 picture of copy ``index`` drawn by mpe2's renderer."""
        return np.ascontiguousarray(self.envs[index].render(), dtype=np.uint8)
