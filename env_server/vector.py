"""Vectorised numpy steppers that reproduce mpe2's trajectories for B copies at once.

Every copy keeps its own ``numpy.random.Generator`` built exactly as mpe2 builds it
(gymnasium's ``seeding.np_random``) and draws from it in mpe2's order, so a copy reset with
seed s follows the same trajectory as ``make_env(task).reset(seed=s)`` stepped with the same
actions. Physics follows ``mpe2._mpe_utils.core.World`` operation by operation (same
summation order of contact forces), so positions agree to rounding (tested to 1e-6).
Physical constants are read from an mpe2 world built by the scenario, not restated here.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from env_server.factory import make_raw_env
from env_server.navigation import (
    MPE2_LOCAL_RATIO,
    PAPER_MAX_CYCLES,
    REWARDED_AGENT,
    check_reward_mode,
)
from env_server.treasure import COLLISION_PENALTY, SHAPING_WEIGHT
from run_contract.options import RewardMode
from run_contract.tasks import Task

#: Unit force of each discrete action {stay, left, right, down, up} (mpe2's ``_set_action``).
ACTION_DIRECTIONS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.float64)
#: mpe2's default action sensitivity when ``agent.accel`` is None.
DEFAULT_SENSITIVITY = 5.0
#: mpe2's collect_treasure spawn box half-width for treasures.
TREASURE_BOUND = 0.95
#: mpe2's per-treasure global reward for a pickup and for a deposit.
EVENT_REWARD = 5.0
#: Where mpe2 parks a picked-up treasure until it respawns.
PARKED = -999.0
#: Sort key mpe2 gives picked-up treasures (they go last in the observation).
DEAD_SORT_KEY = 1e6


def _norm(delta: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of length 2, as mpe2 computes it."""
    return np.sqrt(np.square(delta[..., 0]) + np.square(delta[..., 1]))


def _split_agents(obs: np.ndarray) -> list[np.ndarray]:
    """(B, N, D) float64 observations -> per agent a contiguous (B, D) float32 array."""
    obs = obs.astype(np.float32)
    return [np.ascontiguousarray(obs[:, q]) for q in range(obs.shape[1])]


class _Physics:
    """Per-entity constants of the movable agents of an mpe2 world and its integrator."""

    def __init__(self, world: Any) -> None:
        agents = world.agents
        self.n_agents = len(agents)
        self.dt = float(world.dt)
        self.damping = float(world.damping)
        self.contact_force = float(world.contact_force)
        self.contact_margin = float(world.contact_margin)
        self.size = np.array([a.size for a in agents], dtype=np.float64)
        self.mass = np.array([a.mass for a in agents], dtype=np.float64)[None, :, None]
        sens = [DEFAULT_SENSITIVITY if a.accel is None else a.accel for a in agents]
        self.sensitivity = np.array(sens, dtype=np.float64)[None, :, None]
        self.collide = np.array([a.collide for a in agents], dtype=bool)
        speeds = [a.max_speed for a in agents]
        self.max_speed = None if all(s is None for s in speeds) else np.array(speeds, float)
        if any(not a.movable for a in agents) or any(lm.collide for lm in world.landmarks):
            raise NotImplementedError("vector backend needs movable agents, ghost landmarks")
        if any(a.u_noise for a in agents):
            raise NotImplementedError("vector backend does not model motor noise")

    def action_force(self, actions: np.ndarray) -> np.ndarray:
        """(B, N, 2) control force: unit direction times sensitivity (mpe2 adds 0.0 noise)."""
        return ACTION_DIRECTIONS[actions] * self.sensitivity + 0.0

    def add_contact_forces(self, force: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """Add mpe2's soft contact forces between colliding agents, in mpe2's order."""
        idx = np.flatnonzero(self.collide)
        if idx.size < 2:
            return force
        delta = pos[:, idx, None, :] - pos[:, None, idx, :]  # (B, n, n, 2): p_i - p_j
        dist = _norm(delta)
        dist_min = self.size[idx, None] + self.size[None, idx]
        k = self.contact_margin
        with np.errstate(divide="ignore", invalid="ignore"):
            penetration = np.logaddexp(0, -(dist - dist_min) / k) * k
            pair = self.contact_force * delta / dist[..., None] * penetration[..., None]
        sub = force[:, idx]
        for j in range(idx.size):  # mpe2 adds contributions in increasing partner index
            mask = np.arange(idx.size) != j
            sub[:, mask] = pair[:, mask, j] + sub[:, mask]
        force[:, idx] = sub
        return force

    def integrate(self, pos: np.ndarray, vel: np.ndarray, force: np.ndarray) -> np.ndarray:
        """mpe2's ``integrate_state`` for every agent; updates ``pos`` in place, returns vel."""
        pos += vel * self.dt
        vel = vel * (1 - self.damping)
        vel += (force / self.mass) * self.dt
        if self.max_speed is not None:
            speed = _norm(vel)
            over = speed > self.max_speed[None, :]
            if over.any():
                clipped = vel / speed[..., None] * self.max_speed[None, :, None]
                vel = np.where(over[..., None], clipped, vel)
        return vel


class _VectorBase:
    """Shared bookkeeping: RNGs, step counters, a render env, the reset/step protocol."""

    task = ""

    def __init__(self, n_envs: int, env_kwargs: dict[str, Any]) -> None:
        self.n_envs = n_envs
        self.env_kwargs = env_kwargs
        ref = make_raw_env(self.task, **env_kwargs)
        self.agent_names = list(ref.possible_agents)
        self.obs_dims = [int(ref.observation_space(a).shape[0]) for a in self.agent_names]
        self.n_actions = [int(ref.action_space(a).n) for a in self.agent_names]
        self.max_cycles = int(ref.max_cycles)
        self.physics = _Physics(ref.world)
        self._ref_world = ref.world
        self._render_env: Any = None
        self.rngs: list[np.random.Generator] = [seeding.np_random()[0] for _ in range(n_envs)]
        self.steps = np.zeros(n_envs, dtype=np.int64)
        self.cam_range0 = np.ones(n_envs)
        self._obs: list[np.ndarray] = []

    def reset(self, indices: np.ndarray, seeds: list[int] | None) -> None:
        """Reset copies ``indices`` (reseeding them with ``seeds`` if given)."""
        for i, b in enumerate(indices):
            if seeds is not None:
                self.rngs[b] = seeding.np_random(int(seeds[i]))[0]
            self._reset_copy(int(b))
            self.steps[b] = 0
        self._obs = self._observe()

    def observe(self) -> list[np.ndarray]:
        """Per agent (B, obs_dim) float32 observations of the current state."""
        return self._obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step all copies; return rewards (B, N) float32, terminated, truncated (B,)."""
        rewards = self._step(actions)
        self.steps += 1
        self._obs = self._observe()
        truncated = self.steps >= self.max_cycles
        terminated = np.zeros(self.n_envs, dtype=bool)
        return rewards.astype(np.float32), terminated, truncated

    def render_rgb(self, index: int) -> np.ndarray:
        """Draw copy ``index`` with mpe2's renderer, after loading its state into a world."""
        if self._render_env is None:
            kwargs = {**self.env_kwargs, "render_mode": "rgb_array"}
            self._render_env = make_raw_env(self.task, **kwargs)
        env = self._render_env
        self._load_world(env.world, index)
        env.original_cam_range = self.cam_range0[index]
        return np.ascontiguousarray(env.render(), dtype=np.uint8)

    def close(self) -> None:
        """Close the render env, if one was made."""
        if self._render_env is not None:
            self._render_env.close()
            self._render_env = None

    def _reset_copy(self, b: int) -> None:
        raise NotImplementedError

    def _step(self, actions: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _observe(self) -> list[np.ndarray]:
        raise NotImplementedError

    def _load_world(self, world: Any, b: int) -> None:
        raise NotImplementedError


class VectorNavigation(_VectorBase):
    """Cooperative Navigation for B copies (see :mod:`env_server.navigation`)."""

    task = Task.NAVIGATION

    def __init__(
        self,
        n_envs: int,
        n_agents: int = 3,
        reward_mode: str = "paper",
        max_cycles: int = PAPER_MAX_CYCLES,
        local_ratio: float = MPE2_LOCAL_RATIO,
        **kwargs: Any,
    ) -> None:
        env_kwargs = dict(
            n_agents=n_agents, reward_mode=reward_mode, max_cycles=max_cycles, **kwargs
        )
        self.reward_mode = check_reward_mode(reward_mode)
        if self.reward_mode is RewardMode.SHARED:
            env_kwargs["local_ratio"] = local_ratio
        super().__init__(n_envs, env_kwargs)
        self.n = n_agents
        self.local_ratio = local_ratio
        self.pos = np.zeros((n_envs, n_agents, 2))
        self.vel = np.zeros((n_envs, n_agents, 2))
        self.landmarks = np.zeros((n_envs, n_agents, 2))
        self._others = np.array([[j for j in range(n_agents) if j != i] for i in range(n_agents)])

    def _reset_copy(self, b: int) -> None:
        # mpe2 draws uniform(-1, 1, 2) per agent, then per landmark, from the env's RNG.
        draws = self.rngs[b].uniform(-1, +1, (2 * self.n, 2))
        self.pos[b] = draws[: self.n]
        self.landmarks[b] = draws[self.n :]
        self.vel[b] = 0.0
        self.cam_range0[b] = np.max(np.abs(draws))

    def _step(self, actions: np.ndarray) -> np.ndarray:
        force = self.physics.action_force(actions)
        force = self.physics.add_contact_forces(force, self.pos)
        self.vel = self.physics.integrate(self.pos, self.vel, force)
        return self._rewards()

    def _rewards(self) -> np.ndarray:
        delta = self.pos[:, :, None, :] - self.pos[:, None, :, :]
        dist = _norm(delta)
        dist_min = self.physics.size[:, None] + self.physics.size[None, :]
        hit = (dist < dist_min) & ~np.eye(self.n, dtype=bool)
        collisions = -1.0 * hit.sum(axis=2)
        to_lm = _norm(self.pos[:, :, None, :] - self.landmarks[:, None, :, :])  # (B, N, L)
        nearest = to_lm.min(axis=1)
        coverage = np.zeros(self.n_envs)
        for lm in range(nearest.shape[1]):  # mpe2 subtracts landmark by landmark
            coverage = coverage - nearest[:, lm]
        if self.reward_mode is RewardMode.SHARED:
            return coverage[:, None] * (1 - self.local_ratio) + collisions * self.local_ratio
        rewards = collisions
        rewards[:, REWARDED_AGENT] = collisions[:, REWARDED_AGENT] + coverage
        return rewards

    def _observe(self) -> list[np.ndarray]:
        pos = self.pos
        rel_lm = self.landmarks[:, None, :, :] - pos[:, :, None, :]
        rel_other = pos[:, self._others] - pos[:, :, None, :]
        flat = [self.vel, pos, rel_lm.reshape(self.n_envs, self.n, -1)]
        flat.append(rel_other.reshape(self.n_envs, self.n, -1))
        return _split_agents(np.concatenate(flat, axis=2))

    def snapshot(self) -> dict[str, np.ndarray]:
        """Positions and velocities of every copy (see ``world_snapshot``)."""
        return {
            "agent_pos": self.pos.copy(),
            "agent_vel": self.vel.copy(),
            "landmark_pos": self.landmarks.copy(),
        }

    def _load_world(self, world: Any, b: int) -> None:
        for i, agent in enumerate(world.agents):
            agent.state.p_pos = self.pos[b, i].copy()
            agent.state.p_vel = self.vel[b, i].copy()
        for i, lm in enumerate(world.landmarks):
            lm.state.p_pos = self.landmarks[b, i].copy()


class VectorTreasure(_VectorBase):
    """Cooperative Treasure Collection for B copies (see :mod:`env_server.treasure`).

    Besides each copy's env RNG it keeps the world RNG mpe2 uses for respawns: mpe2 stores
    a deep copy of the env RNG in the world at every reset, before drawing the initial state.
    """

    task = Task.TREASURE

    def __init__(
        self,
        n_envs: int,
        hunters: int = 6,
        banks: int = 2,
        treasures: int | None = None,
        reward_mode: str = "paper",
        max_cycles: int = PAPER_MAX_CYCLES,
        **kwargs: Any,
    ) -> None:
        treasures = hunters if treasures is None else treasures
        env_kwargs = dict(
            hunters=hunters,
            banks=banks,
            treasures=treasures,
            reward_mode=reward_mode,
            max_cycles=max_cycles,
            **kwargs,
        )
        super().__init__(n_envs, env_kwargs)
        self.h, self.k, self.t = hunters, banks, treasures
        self.n = hunters + banks
        self.reward_mode = check_reward_mode(reward_mode)
        self.world_rngs = [copy.deepcopy(r) for r in self.rngs]
        self.pos = np.zeros((n_envs, self.n, 2))
        self.vel = np.zeros((n_envs, self.n, 2))
        self.tpos = np.zeros((n_envs, treasures, 2))
        self.ttype = np.zeros((n_envs, treasures), dtype=np.int64)
        self.alive = np.ones((n_envs, treasures), dtype=bool)
        self.holding = np.full((n_envs, hunters), -1, dtype=np.int64)
        self.treasure_size = float(self._ref_world.landmarks[0].size)
        # Encoding of each agent seen by others: [bank colour one-hot, held colour one-hot].
        self._bank_enc = np.eye(banks)

    def _reset_copy(self, b: int) -> None:
        rng = self.rngs[b]
        self.world_rngs[b] = copy.deepcopy(rng)
        self.pos[b] = rng.uniform(-1.0, 1.0, (self.n, 2))
        self.vel[b] = 0.0
        for lm in range(self.t):  # mpe2: type, then position, treasure by treasure
            self.ttype[b, lm] = int(rng.integers(0, self.k))
            self.tpos[b, lm] = rng.uniform(-TREASURE_BOUND, TREASURE_BOUND, 2)
        self.alive[b] = True
        self.holding[b] = -1
        self.cam_range0[b] = max(np.max(np.abs(self.pos[b])), np.max(np.abs(self.tpos[b])))

    def _step(self, actions: np.ndarray) -> np.ndarray:
        force = self.physics.action_force(actions)
        force = self.physics.add_contact_forces(force, self.pos)
        self.vel = self.physics.integrate(self.pos, self.vel, force)
        dead_before = ~self.alive
        pickups = self._pickups()
        self._respawn(dead_before)
        deposits = self._deposits()
        return self._rewards(EVENT_REWARD * pickups + EVENT_REWARD * deposits)

    def _pickups(self) -> np.ndarray:
        """mpe2's pickup loop (treasure by treasure, first free hunter touching it)."""
        hunters = self.pos[:, : self.h]
        reach = self.treasure_size + self.physics.size[: self.h]
        count = np.zeros(self.n_envs)
        for lm in range(self.t):
            dist = _norm(self.tpos[:, lm, None, :] - hunters)
            touch = (dist < reach) & (self.holding < 0) & self.alive[:, lm, None]
            rows = np.flatnonzero(touch.any(axis=1))
            if rows.size == 0:
                continue
            first = touch[rows].argmax(axis=1)
            self.holding[rows, first] = self.ttype[rows, lm]
            self.alive[rows, lm] = False
            self.tpos[rows, lm] = PARKED
            count[rows] += 1
        return count

    def _respawn(self, dead_before: np.ndarray) -> None:
        """Respawn treasures that were dead before this step, drawing from the world RNG."""
        for b, lm in np.argwhere(dead_before):
            rng = self.world_rngs[b]
            if rng.uniform() <= self._ref_world.landmarks[lm].respawn_prob:
                self.tpos[b, lm] = rng.uniform(-TREASURE_BOUND, TREASURE_BOUND, 2)
                self.ttype[b, lm] = int(rng.integers(0, self.k))
                self.alive[b, lm] = True

    def _deposits(self) -> np.ndarray:
        """Hunters holding colour c that touch bank c deliver (each bank has one colour)."""
        holding = self.holding
        bank = self.h + np.maximum(holding, 0)
        bank_pos = self._agent_pos_at(bank)
        dist = _norm(self.pos[:, : self.h] - bank_pos)
        reach = self.physics.size[: self.h] + self.physics.size[bank]
        deliver = (holding >= 0) & (dist < reach)
        self.holding = np.where(deliver, -1, holding)
        return deliver.sum(axis=1).astype(np.float64)

    def _agent_pos_at(self, index: np.ndarray) -> np.ndarray:
        """Positions (B, H, 2) of the agents ``index`` (B, H) in each copy."""
        return self.pos[np.arange(self.n_envs)[:, None], index]

    def _hunter_distance(self) -> np.ndarray:
        """(B, H) each hunter's distance to its nearest live treasure, or to its bank."""
        hunters = self.pos[:, : self.h]
        to_t = _norm(self.tpos[:, None, :, :] - hunters[:, :, None, :])
        to_t = np.where(self.alive[:, None, :], to_t, np.inf).min(axis=2)
        bank_pos = self._agent_pos_at(self.h + np.maximum(self.holding, 0))
        to_bank = _norm(bank_pos - hunters)
        holds = self.holding >= 0
        dist = np.where(holds, to_bank, to_t)
        has_target = holds | self.alive.any(axis=1)[:, None]
        return np.where(has_target, dist, 0.0)

    def _hunter_collisions(self) -> np.ndarray:
        hunters = self.pos[:, : self.h]
        dist = _norm(hunters[:, :, None, :] - hunters[:, None, :, :])
        size = self.physics.size[: self.h]
        hit = (dist < size[:, None] + size[None, :]) & ~np.eye(self.h, dtype=bool)
        return hit.sum(axis=2).astype(np.float64)

    def _rewards(self, global_reward: np.ndarray) -> np.ndarray:
        dist = self._hunter_distance()
        collisions = self._hunter_collisions()
        rewards = np.zeros((self.n_envs, self.n))
        if self.reward_mode is RewardMode.PAPER:
            rewards[:, : self.h] = -COLLISION_PENALTY * collisions
            shaping = dist.sum(axis=1)
            rewards[:, self.h :] = (global_reward - SHAPING_WEIGHT * shaping)[:, None]
            return rewards
        hunter = -COLLISION_PENALTY * collisions - SHAPING_WEIGHT * dist
        rewards[:, : self.h] = hunter + global_reward[:, None]
        rewards[:, self.h :] = self._bank_shaping() + global_reward[:, None]
        return rewards

    def _bank_shaping(self) -> np.ndarray:
        """mpe2's bank shaping: nearest carrier of its colour, else the hunters' centroid."""
        hunters = self.pos[:, : self.h]
        banks = self.pos[:, self.h :]
        to_h = _norm(banks[:, :, None, :] - hunters[:, None, :, :])  # (B, K, H)
        carries = self.holding[:, None, :] == np.arange(self.k)[None, :, None]
        nearest = np.where(carries, to_h, np.inf).min(axis=2)
        centroid = hunters.mean(axis=1)
        to_centroid = _norm(centroid[:, None, :] - banks)
        return -SHAPING_WEIGHT * np.where(carries.any(axis=2), nearest, to_centroid)

    def _encodings(self) -> np.ndarray:
        """(B, N, 2K) what others see of each agent: [bank colour, held colour] one-hots."""
        enc = np.zeros((self.n_envs, self.n, 2 * self.k))
        held = self.holding[..., None] == np.arange(self.k)
        enc[:, : self.h, self.k :] = held
        enc[:, self.h :, : self.k] = self._bank_enc
        return enc

    def _observe(self) -> list[np.ndarray]:
        pos = self.pos
        b_idx = np.arange(self.n_envs)[:, None, None]
        own = pos[:, :, None, :]
        # Other agents nearest first; Python's sorted is stable, so is this. Giving each
        # agent distance -1 to itself sorts it first, and the first column is dropped.
        d_agents = _norm(pos[:, None, :, :] - own)
        d_agents[:, np.arange(self.n), np.arange(self.n)] = -1.0
        order = np.argsort(d_agents, axis=2, kind="stable")[:, :, 1:]
        table = np.concatenate([pos, self.vel, self._encodings()], axis=2)
        others = table[b_idx, order]
        others[..., :2] -= own
        # Treasures: live ones nearest first, then picked-up ones, zeroed.
        key = np.where(self.alive[:, None, :], _norm(self.tpos[:, None, :, :] - own), DEAD_SORT_KEY)
        t_order = np.argsort(key, axis=2, kind="stable")
        onehot = self.ttype[..., None] == np.arange(self.k)
        t_table = np.concatenate([self.tpos, onehot], axis=2)
        treasures = t_table[b_idx, t_order]
        treasures[..., :2] -= own
        treasures = np.where(self.alive[b_idx, t_order][..., None], treasures, 0.0)
        shape = (self.n_envs, self.n, -1)
        tail = np.concatenate([others.reshape(shape), treasures.reshape(shape)], axis=2)
        held = self.holding[..., None] == np.arange(self.k)
        h = self.h
        hunters = np.concatenate([pos[:, :h], self.vel[:, :h], held, tail[:, :h]], axis=2)
        banks = np.concatenate([pos[:, h:], self.vel[:, h:], tail[:, h:]], axis=2)
        return _split_agents(hunters) + _split_agents(banks)

    def snapshot(self) -> dict[str, np.ndarray]:
        """Positions, velocities, holdings and treasure state (see ``world_snapshot``)."""
        return {
            "agent_pos": self.pos.copy(),
            "agent_vel": self.vel.copy(),
            "landmark_pos": self.tpos.copy(),
            "holding": self.holding.copy(),
            "landmark_type": self.ttype.copy(),
            "alive": self.alive.copy(),
        }

    def _load_world(self, world: Any, b: int) -> None:
        for i, agent in enumerate(world.agents):
            agent.state.p_pos = self.pos[b, i].copy()
            agent.state.p_vel = self.vel[b, i].copy()
            if i < self.h:
                held = int(self.holding[b, i])
                agent.holding = None if held < 0 else held
        for i, lm in enumerate(world.landmarks):
            lm.state.p_pos = self.tpos[b, i].copy()
            lm.type = int(self.ttype[b, i])
            lm.alive = bool(self.alive[b, i])
            lm.color = world.treasure_colors[lm.type].copy()
        self._color_hunters(world)

    @staticmethod
    def _color_hunters(world: Any) -> None:
        """mpe2's colours: grey when empty-handed, 0.85 x treasure colour when holding."""
        empty = np.array([0.85, 0.85, 0.85])
        for agent in world.agents:
            if agent.collector:
                held = agent.holding
                agent.color = empty if held is None else 0.85 * world.treasure_colors[held]


def make_vector_backend(task: str, n_envs: int, **env_kwargs: Any) -> _VectorBase:
    """Vector backend of ``task`` (``render_mode`` is ignored: rendering is on demand)."""
    env_kwargs.pop("render_mode", None)
    if task == Task.NAVIGATION:
        return VectorNavigation(n_envs, **env_kwargs)
    if task == Task.TREASURE:
        return VectorTreasure(n_envs, **env_kwargs)
    raise ValueError(f"unknown task {task!r}")
