"""B copies of a task stepped in lockstep, with per-copy seeding and automatic reset."""

from __future__ import annotations

import logging
from typing import Any, NamedTuple

import numpy as np

from env_server.mpe2_backend import Mpe2Backend
from run_contract.config import BACKENDS

logger = logging.getLogger(__name__)


class StepResult(NamedTuple):
    """What :meth:`BatchedEnv.step` returns (B copies, N agents).

    ``obs``: per agent a (B, obs_dim_q) float32 array, after automatic reset of the copies
    whose episode ended. ``rewards``: (B, N) float32. ``terminated``/``truncated``: (B,) bool
    (mpe2's time limit is a truncation). ``final_obs``: per agent (B, obs_dim_q), the
    observation this step reached before any reset (equal to ``obs`` where nothing ended).
    """

    obs: list[np.ndarray]
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: list[np.ndarray]


def copy_seed(seed: int, index: int) -> int:
    """Seed of copy ``index`` derived from the run seed: SeedSequence([seed, index])."""
    state = np.random.SeedSequence([seed, index]).generate_state(1, dtype=np.uint64)
    return int(state[0])


def _make_backend(task: str, n_envs: int, backend: str, env_kwargs: dict[str, Any]) -> Any:
    if backend == "mpe2":
        return Mpe2Backend(task, n_envs, **env_kwargs)
    if backend == "vector":
        from env_server.vector import make_vector_backend

        return make_vector_backend(task, n_envs, **env_kwargs)
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


class BatchedEnv:
    """``n_envs`` copies of ``make_env(task, **env_kwargs)`` stepped in lockstep.

    Copy ``b`` is seeded with :func:`copy_seed` ``(seed, first_copy + b)``, so the copies of
    ``BatchedEnv(B, seed)`` can be split over several envs (the pipelined rollout, see
    ``RunConfig.rollout_chunks``) without changing any trajectory. ``backend="vector"`` (default)
    steps all copies at once with numpy and reproduces mpe2's trajectories;
    ``backend="mpe2"`` steps B PettingZoo environments one by one.
    """

    def __init__(
        self,
        task: str,
        n_envs: int,
        seed: int,
        backend: str = "vector",
        first_copy: int = 0,
        **env_kwargs: Any,
    ) -> None:
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        if first_copy < 0:
            raise ValueError(f"first_copy must be >= 0, got {first_copy}")
        self.task = task
        self.n_envs = n_envs
        self.first_copy = first_copy
        self.backend_name = backend
        self._backend = _make_backend(task, n_envs, backend, env_kwargs)
        self.agent_names: list[str] = list(self._backend.agent_names)
        self.n_agents = len(self.agent_names)
        self.obs_dims: list[int] = list(self._backend.obs_dims)
        self.n_actions: list[int] = list(self._backend.n_actions)
        self.max_cycles: int = int(self._backend.max_cycles)
        self._pending_seed: int | None = seed
        self._needs_reset = True
        logger.debug(
            "BatchedEnv(%s): %d copies, backend %s, agents %s, obs dims %s",
            task,
            n_envs,
            backend,
            self.agent_names,
            self.obs_dims,
        )

    def reset(self, seed: int | None = None) -> list[np.ndarray]:
        """Reset every copy; return per agent a (B, obs_dim_q) float32 array.

        With ``seed`` every copy b is reseeded from (seed, first_copy + b); with ``None`` each copy
        continues its own random stream (the first reset uses the constructor's seed).
        """
        seed = self._pending_seed if seed is None else seed
        self._pending_seed = None
        seeds = (
            None
            if seed is None
            else [copy_seed(seed, self.first_copy + b) for b in range(self.n_envs)]
        )
        self._backend.reset(np.arange(self.n_envs), seeds)
        self._needs_reset = False
        return self._backend.observe()

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every copy with ``actions`` (B, N) ints; reset copies whose episode ended."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        self._check_actions(actions)
        rewards, terminated, truncated = self._backend.step(actions.astype(np.int64))
        final_obs = self._backend.observe()
        done = np.flatnonzero(terminated | truncated)
        if done.size:
            self._backend.reset(done, None)
            obs = self._backend.observe()
        else:
            obs = final_obs
        return StepResult(obs, rewards, terminated, truncated, final_obs)

    def _check_actions(self, actions: np.ndarray) -> None:
        if actions.shape != (self.n_envs, self.n_agents):
            raise ValueError(f"actions must have shape {(self.n_envs, self.n_agents)}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integers, got {actions.dtype}")
        if actions.min() < 0 or (actions >= np.array(self.n_actions)).any():
            raise ValueError("actions out of range")

    def snapshot(self) -> dict[str, np.ndarray]:
        """World state of every copy (positions, velocities, treasure state), batch first."""
        return self._backend.snapshot()

    def render_rgb(self, index: int = 0) -> np.ndarray:
        """(H, W, 3) uint8 picture of copy ``index`` drawn with mpe2's renderer."""
        if not 0 <= index < self.n_envs:
            raise IndexError(f"copy index {index} out of range 0..{self.n_envs - 1}")
        return self._backend.render_rgb(index)

    def close(self) -> None:
        """Release rendering resources."""
        self._backend.close()
