"""Cooperative Navigation (the paper's section VI-A) on mpe2's ``simple_spread`` world.

The world, its physics, its initial-state distribution and the episode length logic are
mpe2's, unchanged: :class:`NavigationScenario` subclasses mpe2's ``simple_spread`` scenario
and overrides only the observation (the communication slots are dropped) and, in the
``paper`` reward mode, the reward.

Agents ``agent_0 .. agent_{N-1}``; actions ``Discrete(5)`` = {stay, left, right, down, up}.

Observation of agent q (``4N + 2`` float32 values)::

    [own velocity (2), own position (2),
     landmark_l position - own position for l = 0..N-1 (2N),
     agent_j position - own position for j = 0..N-1, j != q, in index order (2(N-1))]

Reward modes:

* ``paper`` (default): agent 0 gets ``-sum_l min_j |p_j - p_l|`` (coverage); every agent
  additionally gets ``-1`` per other agent it collides with (distance < sum of radii).
* ``shared``: mpe2's own reward, ``(1 - r) * coverage + r * collisions`` with
  ``r = local_ratio`` (mpe2's default 0.5), for every agent.
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import EzPickle
from mpe2._mpe_utils.core import Agent
from mpe2._mpe_utils.simple_env import SimpleEnv
from mpe2.simple_spread import simple_spread

from run_contract.options import RewardMode, option

#: mpe2's default weight of the local (collision) term in ``simple_spread``'s shared reward.
MPE2_LOCAL_RATIO = 0.5
#: Episode length of the paper (Table I, "Path len.").
PAPER_MAX_CYCLES = 100
#: Agent that receives the coverage reward in the paper's modified task ("agent 1" there).
REWARDED_AGENT = 0


def check_reward_mode(reward_mode: str) -> RewardMode:
    """``reward_mode`` as a :class:`~run_contract.options.RewardMode`; ValueError if it is
    none of them."""
    return option(RewardMode, reward_mode, "reward_mode")


class NavigationScenario(simple_spread.Scenario):
    """mpe2's ``simple_spread`` scenario with the paper's observation and reward."""

    def __init__(self, reward_mode: str = "paper") -> None:
        super().__init__()
        self.reward_mode = check_reward_mode(reward_mode)

    def observation(self, agent: Agent, world: simple_spread.ExtendedWorld) -> np.ndarray:
        """Own velocity and position, relative landmark and other-agent positions."""
        pos = agent.state.p_pos
        landmarks = [lm.state.p_pos - pos for lm in world.landmarks]
        others = [o.state.p_pos - pos for o in world.agents if o is not agent]
        return np.concatenate([agent.state.p_vel, pos, *landmarks, *others])

    def reward(self, agent: Agent, world: simple_spread.ExtendedWorld) -> float:
        """``paper``: collisions for all, plus coverage for agent 0; ``shared``: mpe2's."""
        collisions = super().reward(agent, world)
        if self.reward_mode is RewardMode.SHARED:
            return collisions
        if agent is world.agents[REWARDED_AGENT]:
            return collisions + self.global_reward(world)
        return collisions


class NavigationEnv(simple_spread.raw_env):
    """AEC environment of Cooperative Navigation (mpe2's ``SimpleEnv`` with our scenario)."""

    def __init__(
        self,
        n_agents: int = 3,
        reward_mode: str = "paper",
        max_cycles: int = PAPER_MAX_CYCLES,
        render_mode: str | None = None,
        local_ratio: float = MPE2_LOCAL_RATIO,
        dynamic_rescaling: bool = True,
    ) -> None:
        EzPickle.__init__(
            self,
            n_agents=n_agents,
            reward_mode=reward_mode,
            max_cycles=max_cycles,
            render_mode=render_mode,
            local_ratio=local_ratio,
            dynamic_rescaling=dynamic_rescaling,
        )
        scenario = NavigationScenario(reward_mode=reward_mode)
        world = scenario.make_world(n_agents)
        SimpleEnv.__init__(
            self,
            scenario=scenario,
            world=world,
            render_mode=render_mode,
            max_cycles=max_cycles,
            continuous_actions=False,
            # The paper's rewards are per agent: SimpleEnv then uses scenario.reward alone.
            local_ratio=local_ratio if scenario.reward_mode is RewardMode.SHARED else None,
            dynamic_rescaling=dynamic_rescaling,
        )
        self.metadata["name"] = "matrpo_navigation_v0"
