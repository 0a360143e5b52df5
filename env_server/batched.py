"""B copies of a task stepped in lockstep, with per-copy seeding and automatic reset."""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, NamedTuple

import numpy as np

from env_server.mpe2_backend import Mpe2Backend
from env_server.parallel_backend import ParallelEnvBackend, build_env, inspect_env
from run_contract.config import BACKENDS, RunConfig
from run_contract.options import EnvBackend
from run_contract.spaces import ActionSpace, box_dim

logger = logging.getLogger(__name__)


class StepResult(NamedTuple):
    """What :meth:`BatchedEnv.step` returns (B copies, N agents).

    ``obs``: per agent a (B, obs_dim_q) float32 array, after automatic reset of the copies
    whose episode ended. ``rewards``: (B, N) float32. ``terminated``/``truncated``: (B, N) bool,
    per agent (mpe2's time limit is a truncation); a copy's episode ends for every agent at
    once (:attr:`ended`), and then each agent is either terminated or truncated.
    ``final_obs``: per agent (B, obs_dim_q), the observation this step reached before any reset
    (equal to ``obs`` where nothing ended).
    """

    obs: list[np.ndarray]
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: list[np.ndarray]

    @property
    def ended(self) -> np.ndarray:
        """(B,) bool: the copies whose episode this step ended (and that were reset)."""
        return np.logical_or(self.terminated, self.truncated).any(axis=1)


def team_flags(
    terminated: np.ndarray, truncated: np.ndarray, n_agents: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent (B, N) flags from a backend's (B,) or (B, N) ones: where any agent's episode
    ended the copy's ends, and each agent not terminated there counts as truncated."""
    terminated = np.broadcast_to(
        np.asarray(terminated, bool).reshape(len(terminated), -1), (len(terminated), n_agents)
    )
    truncated = np.broadcast_to(
        np.asarray(truncated, bool).reshape(len(truncated), -1), (len(truncated), n_agents)
    )
    ended = (terminated | truncated).any(axis=1, keepdims=True)
    return terminated.copy(), ended & ~terminated


def copy_seed(seed: int, index: int) -> int:
    """Seed of copy ``index`` derived from the run seed: SeedSequence([seed, index])."""
    state = np.random.SeedSequence([seed, index]).generate_state(1, dtype=np.uint64)
    return int(state[0])


FACTORY = "factory"
"""BatchedEnv's backend for an env factory ``package.module:callable`` (the generic stepper)."""


def _make_backend(task: str, n_envs: int, backend: str, env_kwargs: dict[str, Any]) -> Any:
    if backend == FACTORY:
        return ParallelEnvBackend(lambda: build_env(task, **env_kwargs), n_envs)
    if backend == EnvBackend.MPE2:
        return Mpe2Backend(task, n_envs, **env_kwargs)
    if backend == EnvBackend.VECTOR:
        from env_server.vector import make_vector_backend

        return make_vector_backend(task, n_envs, **env_kwargs)
    raise ValueError(f"backend must be one of {(*BACKENDS, FACTORY)}, got {backend!r}")


class BatchedEnv:
    """``n_envs`` copies of ``make_env(task, **env_kwargs)`` stepped in lockstep (with
    ``backend="factory"``, ``task`` is an env factory ``package.module:callable``).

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
        """per agent: the number of choices, or d for a box."""
        self.action_spaces: list[ActionSpace] = list(
            getattr(self._backend, "action_spaces", map(ActionSpace.discrete, self.n_actions))
        )
        self.box: int | None = box_dim(self.action_spaces)
        """d when the agents act in boxes (actions float (B, N, d)), None for discrete."""
        cycles = self._backend.max_cycles
        self.max_cycles: int | None = None if cycles is None else int(cycles)
        """episode length, where the env declares one (mpe2's ``max_cycles``)."""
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
        """Step every copy with ``actions`` (B, N) ints, or (B, N, d) floats for box action
        spaces (clipped to each box by the env's backend); reset copies whose episode ended."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        self._check_actions(actions)
        kind = np.int64 if self.box is None else np.float32
        rewards, terminated, truncated = self._backend.step(actions.astype(kind))
        terminated, truncated = team_flags(terminated, truncated, self.n_agents)
        final_obs = self._backend.observe()
        done = np.flatnonzero((terminated | truncated).any(axis=1))
        if done.size:
            self._backend.reset(done, None)
            obs = self._backend.observe()
        else:
            obs = final_obs
        return StepResult(obs, rewards, terminated, truncated, final_obs)

    def _check_actions(self, actions: np.ndarray) -> None:
        if self.box is not None:
            shape = (self.n_envs, self.n_agents, self.box)
            if actions.shape != shape or not np.issubdtype(actions.dtype, np.floating):
                raise ValueError(f"actions must be floats of shape {shape}, got {actions.shape}")
            if not np.isfinite(actions).all():
                raise ValueError("actions hold NaN or inf")
            return
        if actions.shape != (self.n_envs, self.n_agents):
            raise ValueError(f"actions must have shape {(self.n_envs, self.n_agents)}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integers, got {actions.dtype}")
        if actions.min() < 0 or (actions >= np.array(self.n_actions)).any():
            raise ValueError("actions out of range")

    def snapshot(self) -> dict[str, np.ndarray]:
        """World state of every copy (positions, velocities, treasure state), batch first."""
        self._needs_world("snapshot")
        return self._backend.snapshot()

    def _needs_world(self, what: str) -> None:
        if not hasattr(self._backend, what):
            raise NotImplementedError(f"{what} needs one of the paper's tasks, not {self.task!r}")

    def render_rgb(self, index: int = 0) -> np.ndarray:
        """(H, W, 3) uint8 picture of copy ``index`` drawn with mpe2's renderer."""
        if not 0 <= index < self.n_envs:
            raise IndexError(f"copy index {index} out of range 0..{self.n_envs - 1}")
        self._needs_world("render_rgb")
        return self._backend.render_rgb(index)

    def close(self) -> None:
        """Release rendering resources."""
        self._backend.close()


def open_env(
    cfg: RunConfig, n_envs: int | None = None, first_copy: int = 0, seed: int | None = None
) -> BatchedEnv:
    """The run's batched env: ``n_envs`` copies (default B) of its task, or of its env factory
    (``cfg.env``, stepped by the generic stepper), seeded from ``seed`` (default the run's)."""
    n_envs = cfg.episodes if n_envs is None else n_envs
    seed = cfg.seed if seed is None else seed
    task, backend = (cfg.env, FACTORY) if cfg.env else (cfg.task, cfg.env_backend)
    return BatchedEnv(task, n_envs, seed, backend, first_copy=first_copy, **cfg.env_kwargs())


def with_env_spaces(cfg: RunConfig) -> RunConfig:
    """``cfg`` with ``env_spaces`` read off one copy of its env factory, so no other process
    needs to build one (``cfg`` itself for the paper's tasks). Raises EnvSpecError for a
    factory that cannot be loaded or an env the algorithm cannot train."""
    if not cfg.env:
        return cfg
    return dataclasses.replace(cfg, env_spaces=inspect_env(cfg.env, **cfg.env_kwargs()))
