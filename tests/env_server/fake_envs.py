"""Small PettingZoo envs for the generic stepper's tests (``--env tests.env_server.fake_envs:...``).

``relay``: two agents with different observation and action sizes. Agent ``a`` observes 3
floats and picks one of 3 actions, ``b`` observes 2 and picks one of 4; rewards depend on both
actions and the step, so a wrong column or agent order shows. Agent ``a`` terminates after
``a_dies_at`` steps (if given), everyone is truncated after ``max_cycles``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec


class Relay(ParallelEnv):
    metadata = {"name": "relay_v0", "render_modes": []}

    def __init__(
        self,
        max_cycles: int = 5,
        a_dies_at: int | None = None,
        obs_space: Any = None,
        action_space_b: Any = None,
        late_agent: bool = False,
    ) -> None:
        self.possible_agents = ["a", "b"]
        self.max_cycles, self.a_dies_at, self.late_agent = max_cycles, a_dies_at, late_agent
        self._obs_spaces = {
            "a": obs_space or spaces.Box(-10, 10, (3,), np.float32),
            "b": spaces.Box(-10, 10, (2,), np.float32),
        }
        self._act_spaces = {"a": spaces.Discrete(3), "b": action_space_b or spaces.Discrete(4)}
        self.rng = np.random.default_rng(0)

    def observation_space(self, agent: str) -> Any:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> Any:
        return self._act_spaces[agent]

    def _obs(self) -> dict[str, np.ndarray]:
        x = self.state
        return {"a": x[:3].copy(), "b": x[3:].copy()}

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self.state = self.rng.normal(size=5).astype(np.float32)
        self.agents = ["b"] if self.late_agent else list(self.possible_agents)
        obs = self._obs()
        return {n: obs[n] for n in self.agents}, {n: {} for n in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        self.t += 1
        a, b = int(actions["a"]), int(actions["b"])
        self.state = (self.state + np.array([a, -a, 0.5, b, -b], np.float32) * 0.1).astype(
            np.float32
        )
        rew = {"a": float(a - b) + 0.01 * self.t, "b": float(2 * b) - 0.1 * a}
        dead = self.a_dies_at is not None and self.t >= self.a_dies_at
        term = {"a": dead, "b": False}
        trunc = {n: self.t >= self.max_cycles and not term[n] for n in self.agents}
        obs = self._obs()
        out = (
            {n: obs[n] for n in self.agents},
            {n: rew[n] for n in self.agents},
            {n: term[n] for n in self.agents},
            trunc,
            {n: {} for n in self.agents},
        )
        self.agents = [n for n in self.agents if not (term[n] or trunc[n])]
        return out


def relay(**kwargs: Any) -> Relay:
    """The parallel env."""
    return Relay(**kwargs)


def relay_aec(**kwargs: Any) -> Any:
    """The same env as an AEC env (the generic stepper converts it back)."""
    return parallel_to_aec(Relay(**kwargs))


def image_relay(**kwargs: Any) -> Relay:
    """Agent ``a`` observes a 2×2×3 image."""
    return Relay(obs_space=spaces.Box(0, 1, (2, 2, 3), np.float32), **kwargs)


def dict_relay(**kwargs: Any) -> Relay:
    """Agent ``a`` observes a Dict."""
    box = spaces.Box(0, 1, (3,), np.float32)
    return Relay(obs_space=spaces.Dict({"x": box}), **kwargs)


def multidiscrete_relay(**kwargs: Any) -> Relay:
    """Agent ``b`` acts in a MultiDiscrete space."""
    return Relay(action_space_b=spaces.MultiDiscrete([2, 3]), **kwargs)


def shifted_relay(**kwargs: Any) -> Relay:
    """Agent ``b``'s Discrete actions start at 1."""
    return Relay(action_space_b=spaces.Discrete(4, start=1), **kwargs)


def late_relay(**kwargs: Any) -> Relay:
    """Agent ``a`` is absent after reset."""
    return Relay(late_agent=True, **kwargs)


def not_an_env(**kwargs: Any) -> object:
    """Returns something that is no env."""
    return object()


NOT_CALLABLE = 3
