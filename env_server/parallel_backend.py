"""B copies of any PettingZoo ``ParallelEnv``, stepped one by one: the generic batched stepper.

It serves an environment brought by the user (``matrpo-run --env package.module:factory``) and,
through :class:`~env_server.mpe2_backend.Mpe2Backend`, mpe2's own versions of the paper's
tasks. What a factory must return, and what happens when one agent's episode ends before the
others', is in docs/environments.md ("Bring your own environment").
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces as gym_spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import aec_to_parallel

from run_contract.spaces import ActionSpace, AgentSpace, box_dim

FLATTEN_HINT = (
    "matrpo-bus trains on flat float observations: wrap the env in a flattening wrapper in "
    "your factory, e.g. supersuit.flatten_v0(env) for a Box of any shape"
)


class EnvSpecError(ValueError):
    """An env factory that cannot be loaded, or an env the algorithm cannot train."""


def load_factory(spec: str) -> Callable[..., Any]:
    """The callable named by ``'package.module:attr'`` (attr may be dotted, ``mod:Cls.make``).

    The module is looked up on the Python path, then under the current directory (as
    ``python -m`` would: a console script's path does not include it)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise EnvSpecError(f"env {spec!r}: expected 'package.module:callable'")
    try:
        obj: Any = _import(module_name)
    except ImportError as err:
        raise EnvSpecError(f"env {spec!r}: cannot import {module_name!r} ({err})") from err
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise EnvSpecError(f"env {spec!r}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise EnvSpecError(f"env {spec!r}: {attr!r} is not callable")
    return obj


def _import(module_name: str) -> Any:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        here = os.getcwd()
        top = module_name.split(".")[0]
        if err.name != top or here in sys.path or "" in sys.path:
            raise
        sys.path.append(here)
        return importlib.import_module(module_name)


def build_env(spec: str, **kwargs: Any) -> ParallelEnv:
    """One copy from the factory ``spec`` called with ``kwargs``; an AEC env is converted."""
    try:
        env = load_factory(spec)(**kwargs)
    except TypeError as err:  # most often a keyword the factory does not take
        raise EnvSpecError(f"env {spec!r} called with {kwargs}: {err}") from err
    if isinstance(env, AECEnv):
        env = aec_to_parallel(env)
    if not isinstance(env, ParallelEnv):
        raise EnvSpecError(
            f"env {spec!r} returned a {type(env).__name__}, not a pettingzoo ParallelEnv"
        )
    return env


def observation_size(name: str, space: Any) -> int:
    """The size of agent ``name``'s observation: a 1-D float Box only (else EnvSpecError)."""
    if not isinstance(space, gym_spaces.Box):
        raise EnvSpecError(
            f"agent {name!r} observes a {type(space).__name__} space; {FLATTEN_HINT}, or "
            "gymnasium.spaces.flatten for Dict/Tuple spaces"
        )
    if len(space.shape) != 1:
        raise EnvSpecError(f"agent {name!r} observes a Box of shape {space.shape}; {FLATTEN_HINT}")
    return int(space.shape[0])


def action_space(name: str, space: Any) -> ActionSpace:
    """Agent ``name``'s action space as :class:`ActionSpace` (Discrete from 0, or a 1-D Box)."""
    if isinstance(space, gym_spaces.Discrete):
        if int(space.start) != 0:
            raise EnvSpecError(
                f"agent {name!r}: Discrete actions must start at 0, not {space.start}"
            )
        return ActionSpace.discrete(int(space.n))
    if isinstance(space, gym_spaces.Box) and len(space.shape) == 1:
        return ActionSpace.box(space.low.tolist(), space.high.tolist())
    raise EnvSpecError(
        f"agent {name!r} acts in a {space}; supported are Discrete(n) and 1-D Box action spaces"
    )


def env_agent_spaces(env: ParallelEnv) -> tuple[AgentSpace, ...]:
    """Every agent of ``env`` (``possible_agents`` order) with its sizes; EnvSpecError for an
    env the algorithm cannot train."""
    names = list(env.possible_agents)
    if not names:
        raise EnvSpecError("the env has no possible_agents")
    spaces = tuple(
        AgentSpace(
            str(n),
            observation_size(n, env.observation_space(n)),
            action_space(n, env.action_space(n)),
        )
        for n in names
    )
    try:
        box_dim([s.action for s in spaces])
    except ValueError as err:
        raise EnvSpecError(str(err)) from None
    return spaces


def inspect_env(spec: str, **kwargs: Any) -> tuple[AgentSpace, ...]:
    """The agents of the env factory ``spec`` and their spaces, read off one copy (then closed):
    what the launcher writes into ``RunConfig.env_spaces``."""
    env = build_env(spec, **kwargs)
    try:
        return env_agent_spaces(env)
    finally:
        env.close()


class ParallelEnvBackend:
    """B copies of ``make_one()``, each stepped through PettingZoo's parallel API.

    Every agent of ``possible_agents`` must be present after each reset. When any agent of a
    copy terminates or is truncated, that copy's episode ends for the whole team (the batched
    env resets it): the agents that terminated are reported terminated, the others truncated,
    so each learner's value target is right (zero beyond a termination, bootstrapped beyond a
    cut).
    """

    def __init__(self, make_one: Callable[[], ParallelEnv], n_envs: int) -> None:
        self.envs = [make_one() for _ in range(n_envs)]
        self.spaces = env_agent_spaces(self.envs[0])
        self.agent_names: list[str] = [s.name for s in self.spaces]
        self.obs_dims = [s.obs_dim for s in self.spaces]
        self.action_spaces = [s.action for s in self.spaces]
        self.n_actions = [s.action.size for s in self.spaces]
        # float32 bounds per agent, built once (the rollout clips every step)
        self._bounds = [
            (np.asarray(a.low, np.float32), np.asarray(a.high, np.float32))
            for a in self.action_spaces
        ]
        cycles = getattr(self.envs[0].unwrapped, "max_cycles", None)
        self.max_cycles: int | None = None if cycles is None else int(cycles)
        self.n_envs = n_envs
        self._obs = [np.zeros((n_envs, d), dtype=np.float32) for d in self.obs_dims]

    def _store_obs(self, b: int, obs: dict[str, Any]) -> None:
        for q, name in enumerate(self.agent_names):
            if name in obs:  # an agent gone from the dict keeps its last observation
                self._obs[q][b] = np.asarray(obs[name], dtype=np.float32).reshape(-1)

    def reset(self, indices: np.ndarray, seeds: list[int] | None) -> None:
        """Reset copies ``indices``; ``seeds`` (one per index) reseeds them, None continues."""
        for i, b in enumerate(indices):
            seed = None if seeds is None else int(seeds[i])
            obs, _ = self.envs[b].reset(seed=seed)
            missing = [n for n in self.agent_names if n not in obs]
            if missing:
                raise EnvSpecError(
                    f"agents {missing} have no observation after reset: every possible agent "
                    "must be present from the start of an episode"
                )
            self._store_obs(int(b), obs)

    def observe(self) -> list[np.ndarray]:
        """Current observations, per agent a (B, obs_dim) float32 array (copies)."""
        return [o.copy() for o in self._obs]

    def _env_action(self, q: int, value: np.ndarray) -> Any:
        if self.action_spaces[q].is_discrete:
            return int(value)
        # the policy's Gaussian samples are unbounded: the env gets them clipped to its box
        # (in the box's own float32: gymnasium's Box.contains refuses a float64 action)
        low, high = self._bounds[q]
        return np.clip(value, low, high).astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step every copy with ``actions`` (B, N[, d]); return rewards (B, N) float32 and
        per-agent terminated, truncated (B, N) bool."""
        n_envs, n_agents = self.n_envs, len(self.agent_names)
        rewards = np.zeros((n_envs, n_agents), dtype=np.float32)
        terminated = np.zeros((n_envs, n_agents), dtype=bool)
        truncated = np.zeros((n_envs, n_agents), dtype=bool)
        for b, env in enumerate(self.envs):
            act = {
                name: self._env_action(q, actions[b, q])
                for q, name in enumerate(self.agent_names)
                if name in env.agents
            }
            obs, rew, term, trunc, _ = env.step(act)
            self._store_obs(b, obs)
            for q, name in enumerate(self.agent_names):
                rewards[b, q] = float(rew.get(name, 0.0))
                terminated[b, q] = bool(term.get(name, False))
                truncated[b, q] = bool(trunc.get(name, False))
        return rewards, terminated, truncated

    def close(self) -> None:
        """Close every copy."""
        for env in self.envs:
            env.close()
