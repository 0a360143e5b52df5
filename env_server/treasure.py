"""Cooperative Treasure Collection (the paper's section VI-A) on mpe2's ``collect_treasure``.

The world, physics, pickup/deposit/respawn logic and observations are mpe2's, unchanged:
:class:`TreasureScenario` subclasses mpe2's ``collect_treasure`` scenario, renames the agents
to the paper's terms and, in the ``paper`` reward mode, overrides the reward.

Agent order (mpe2's world order): ``hunter_0 .. hunter_{H-1}`` then ``bank_0 .. bank_{K-1}``.
As a cycle this is the paper's ring Bank1-Bank2-Hunter1-..-Hunter6-Bank1 (a ring has no
start), so the default ring over indices 0..N-1 is the paper's topology. Bank ``k`` accepts
treasures of colour (type) ``k``. Actions ``Discrete(5)`` = {stay, left, right, down, up}.

Observation (mpe2's; ``K`` colours, ``T`` treasures, ``N = H + K`` agents)::

    [own position (2), own velocity (2), (hunters only) one-hot of the colour held (K),
     for each other agent, nearest first: relative position (2), velocity (2),
        [bank-colour one-hot (K), held-colour one-hot (K)],
     for each treasure, live ones nearest first then picked-up ones:
        relative position (2), colour one-hot (K) (zeros for picked-up treasures)]

    hunter: 4 + K + (N-1)(4 + 2K) + T(2 + K)      (86 for 6 + 2 with T = 6)
    bank:   4     + (N-1)(4 + 2K) + T(2 + K)      (84 for 6 + 2 with T = 6)

Reward modes:

* ``paper`` (default): each bank gets ``+5`` per treasure picked up and ``+5`` per treasure
  deposited in the step, minus ``0.1 * sum_h d_h`` where ``d_h`` is hunter h's distance to its
  nearest live treasure, or, when it holds one, to the bank of that colour. Each hunter gets
  only ``-5`` per other hunter it overlaps.
* ``shared``: mpe2's own reward (global pickup/deposit reward plus per-agent shaping).
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import EzPickle
from mpe2._mpe_utils.simple_env import SimpleEnv
from mpe2.collect_treasure import collect_treasure
from mpe2.collect_treasure.collect_treasure import ExtendedAgent, ExtendedWorld

from env_server.navigation import PAPER_MAX_CYCLES, check_reward_mode
from run_contract.options import RewardMode

#: Penalty per other hunter a hunter overlaps (mpe2's value, kept by the paper).
COLLISION_PENALTY = 5.0
#: Weight of the distance shaping term (mpe2's value).
SHAPING_WEIGHT = 0.1


class TreasureScenario(collect_treasure.Scenario):
    """mpe2's ``collect_treasure`` scenario with the paper's reward and agent names."""

    def __init__(self, reward_mode: str = "paper") -> None:
        super().__init__()
        self.reward_mode = check_reward_mode(reward_mode)

    def make_world(
        self, num_collectors: int = 6, num_deposits: int = 2, num_treasures: int = 6
    ) -> ExtendedWorld:
        """mpe2's world, with agents named ``hunter_i`` and ``bank_k``."""
        world = super().make_world(num_collectors, num_deposits, num_treasures)
        for i, agent in enumerate(world.agents):
            agent.name = f"hunter_{i}" if agent.collector else f"bank_{agent.d_i}"
        return world

    def hunter_distance(self, hunter: ExtendedAgent, world: ExtendedWorld) -> float:
        """Distance to the nearest live treasure, or to the matching bank when holding one."""
        if hunter.holding is None:
            targets = [lm.state.p_pos for lm in world.landmarks if lm.alive]
        else:
            targets = [d.state.p_pos for d in self.deposits(world) if d.d_i == hunter.holding]
        if not targets:
            return 0.0
        return float(min(np.linalg.norm(t - hunter.state.p_pos) for t in targets))

    def hunter_collisions(self, hunter: ExtendedAgent, world: ExtendedWorld) -> int:
        """Number of other hunters overlapping ``hunter``."""
        return sum(
            1 for o in self.collectors(world) if o is not hunter and self._is_collision(hunter, o)
        )

    def reward(self, agent: ExtendedAgent, world: ExtendedWorld) -> float:
        """``paper``: banks get collection reward and hunter shaping, hunters collisions."""
        if self.reward_mode is RewardMode.SHARED:
            return super().reward(agent, world)
        if agent.collector:
            return -COLLISION_PENALTY * self.hunter_collisions(agent, world)
        shaping = sum(self.hunter_distance(h, world) for h in self.collectors(world))
        return self._global_reward(world) - SHAPING_WEIGHT * shaping


class TreasureEnv(collect_treasure.raw_env):
    """AEC environment of Cooperative Treasure Collection (mpe2's env with our scenario)."""

    def __init__(
        self,
        hunters: int = 6,
        banks: int = 2,
        treasures: int | None = None,
        reward_mode: str = "paper",
        max_cycles: int = PAPER_MAX_CYCLES,
        render_mode: str | None = None,
        dynamic_rescaling: bool = True,
    ) -> None:
        treasures = hunters if treasures is None else treasures
        EzPickle.__init__(
            self,
            hunters=hunters,
            banks=banks,
            treasures=treasures,
            reward_mode=reward_mode,
            max_cycles=max_cycles,
            render_mode=render_mode,
            dynamic_rescaling=dynamic_rescaling,
        )
        scenario = TreasureScenario(reward_mode=reward_mode)
        world = scenario.make_world(hunters, banks, treasures)
        SimpleEnv.__init__(
            self,
            scenario=scenario,
            world=world,
            render_mode=render_mode,
            max_cycles=max_cycles,
            continuous_actions=False,
            dynamic_rescaling=dynamic_rescaling,
        )
        self.metadata["name"] = "matrpo_treasure_v0"
