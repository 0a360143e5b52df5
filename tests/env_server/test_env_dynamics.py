"""The dynamics are mpe2's: same seed and actions give mpe2's unmodified trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from env_helpers import greedy_nav_actions, greedy_treasure_actions, world_state

from env_server import BatchedEnv, copy_seed, make_env
from env_server.factory import make_mpe2_original

TOL = 1e-6


def _mpe2_env(task: str, kwargs: dict, max_cycles: int):
    return make_mpe2_original(task, max_cycles, **kwargs)


def _sorted_blocks(obs: np.ndarray, start: int, count: int, size: int) -> tuple:
    """The ``count`` blocks of ``size`` values from ``start``: their nearest-first distances
    (the first two values are a relative position) and the blocks in lexicographic order."""
    blocks = obs[start : start + count * size].reshape(count, size)
    dists = np.sqrt(np.sum(np.square(blocks[:, :2]), axis=1))
    return dists, blocks[np.lexsort(blocks.T[::-1])]


def _assert_same_observation(ours, theirs, task: str, kwargs: dict, q: int) -> None:
    """Equal observations; for treasure, entities at exactly the same distance may come in
    either order: mpe2 1.2 sorts them with ``np.argsort`` (not stable, its order of ties is
    unspecified), mpe2 1.0-1.1 with Python's stable ``sorted``. Everything else is exact."""
    if task == "navigation":
        np.testing.assert_array_equal(ours, theirs)
        return
    hunters, banks = kwargs["hunters"], kwargs["banks"]
    n_others, n_treasures = hunters + banks - 1, hunters
    own = 4 + (banks if q < hunters else 0)
    np.testing.assert_array_equal(ours[:own], theirs[:own])
    treasures_at = own + n_others * (4 + 2 * banks)
    for start, count, size in (
        (own, n_others, 4 + 2 * banks),
        (treasures_at, n_treasures, 2 + banks),
    ):
        (d_ours, b_ours), (d_theirs, b_theirs) = (
            _sorted_blocks(o, start, count, size) for o in (ours, theirs)
        )
        np.testing.assert_array_equal(d_ours, d_theirs)
        np.testing.assert_array_equal(b_ours, b_theirs)
    assert ours.shape == theirs.shape == (treasures_at + n_treasures * (2 + banks),)


def _greedy(task: str):
    return greedy_nav_actions if task == "navigation" else greedy_treasure_actions


def _assert_same_world(ours: dict, theirs: dict, atol: float = 0.0) -> None:
    assert ours.keys() <= theirs.keys()
    for key, value in ours.items():
        np.testing.assert_allclose(value, theirs[key], atol=atol, rtol=0, err_msg=key)


CASES = [
    ("navigation", {"n_agents": 3}),
    ("navigation", {"n_agents": 6}),
    ("treasure", {"hunters": 6, "banks": 2}),
]


@pytest.mark.parametrize(("task", "kwargs"), CASES)
def test_env_matches_unmodified_mpe2(task: str, kwargs: dict) -> None:
    """Our PettingZoo env vs mpe2's: states, observations and (shared) rewards."""
    ours = make_env(task, reward_mode="shared", max_cycles=100, **kwargs)
    theirs = _mpe2_env(task, kwargs, max_cycles=100)
    obs_o, _ = ours.reset(seed=21)
    obs_t, _ = theirs.reset(seed=21)
    rng = np.random.default_rng(0)
    names_o, names_t = ours.possible_agents, theirs.possible_agents
    while ours.agents:
        wo, wt = world_state(ours.unwrapped.world), world_state(theirs.unwrapped.world)
        _assert_same_world(wo, wt)
        for a, b in zip(
            names_o, names_t, strict=True
        ):  # ours drops mpe2's trailing comm slots only
            np.testing.assert_array_equal(obs_o[a], obs_t[b][: obs_o[a].shape[0]])
        acts = _greedy(task)({k: v[None] for k, v in wo.items()}, rng)[0].tolist()
        obs_o, rew_o, _, trunc_o, _ = ours.step(dict(zip(names_o, acts, strict=True)))
        obs_t, rew_t, _, trunc_t, _ = theirs.step(dict(zip(names_t, acts, strict=True)))
        assert [rew_o[a] for a in names_o] == [rew_t[b] for b in names_t]
        assert list(trunc_o.values()) == list(trunc_t.values())
    assert not theirs.agents


def _stack(states: list[dict]) -> dict:
    return {k: np.stack([s[k] for s in states]) for k in states[0]}


def _mpe2_reference_rollout(task, kwargs, n_envs, seed, max_cycles, actions_fn, n_steps):
    """Step n_envs unmodified mpe2 envs one by one (auto-reset), yielding world states."""
    envs = [_mpe2_env(task, kwargs, max_cycles) for _ in range(n_envs)]
    for b, env in enumerate(envs):
        env.reset(seed=copy_seed(seed, b))
    states = [world_state(e.unwrapped.world) for e in envs]
    yield states
    for t in range(n_steps):
        acts = actions_fn(t, _stack(states))
        for b, env in enumerate(envs):
            env.step(dict(zip(env.possible_agents, acts[b].tolist(), strict=True)))
            if not env.agents:
                env.reset()
        states = [world_state(e.unwrapped.world) for e in envs]
        yield states


@pytest.mark.parametrize(
    ("task", "kwargs"),
    CASES + [("treasure", {"hunters": 9, "banks": 3})],
)
def test_vector_backend_reproduces_mpe2(task: str, kwargs: dict) -> None:
    """The numpy stepper follows unmodified mpe2 to 1e-6, across automatic resets."""
    n_envs, seed, max_cycles, n_steps = 3, 17, 40, 90
    vec = BatchedEnv(task, n_envs, seed, backend="vector", max_cycles=max_cycles, **kwargs)
    vec.reset()
    rng = np.random.default_rng(5)
    log = []

    def actions_fn(t, snap):
        acts = _greedy(task)(snap, rng)
        log.append(acts)
        return acts

    ref = _mpe2_reference_rollout(task, kwargs, n_envs, seed, max_cycles, actions_fn, n_steps)
    first = next(ref)
    _assert_same_world(vec.snapshot(), _stack(first), TOL)
    for t, states in enumerate(ref):
        vec.step(log[t])
        _assert_same_world(vec.snapshot(), _stack(states), TOL)
    assert len(log) == n_steps


@pytest.mark.parametrize(("task", "kwargs"), [CASES[1], CASES[2]])
def test_vector_physics_on_extreme_states(task: str, kwargs: dict) -> None:
    """One step from crowded, fast states (contacts, speed limit) equals mpe2's world step."""
    n_envs = 5
    vec = BatchedEnv(task, n_envs, 0, backend="vector", **kwargs)
    vec.reset()
    rng = np.random.default_rng(7)
    shape = (n_envs, vec.n_agents, 2)
    start_pos = rng.uniform(-0.2, 0.2, shape)  # agents overlap
    start_vel = rng.uniform(-3.0, 3.0, shape)  # beyond any max_speed
    vec._backend.pos[:] = start_pos
    vec._backend.vel[:] = start_vel
    actions = rng.integers(0, 5, (n_envs, vec.n_agents))
    vec.step(actions)
    ours = vec.snapshot()
    for b in range(n_envs):
        env = make_env(task, **kwargs)
        env.reset(seed=0)
        for i, agent in enumerate(env.unwrapped.world.agents):
            agent.state.p_pos = start_pos[b, i].copy()
            agent.state.p_vel = start_vel[b, i].copy()
        env.step(dict(zip(env.possible_agents, actions[b].tolist(), strict=True)))
        theirs = world_state(env.unwrapped.world)
        np.testing.assert_allclose(ours["agent_pos"][b], theirs["agent_pos"], atol=TOL, rtol=0)
        np.testing.assert_allclose(ours["agent_vel"][b], theirs["agent_vel"], atol=TOL, rtol=0)


def _load(world, snap: dict, b: int) -> None:
    """Write copy b of a vector snapshot into an mpe2 world."""
    for i, agent in enumerate(world.agents):
        agent.state.p_pos = snap["agent_pos"][b, i].copy()
        agent.state.p_vel = snap["agent_vel"][b, i].copy()
        if "holding" in snap and i < len(snap["holding"][b]):
            held = int(snap["holding"][b, i])
            agent.holding = None if held < 0 else held
    for i, lm in enumerate(world.landmarks):
        lm.state.p_pos = snap["landmark_pos"][b, i].copy()
        if "alive" in snap:
            lm.alive = bool(snap["alive"][b, i])
            lm.type = int(snap["landmark_type"][b, i])


@pytest.mark.parametrize(("task", "kwargs"), CASES)
def test_vector_observations_on_odd_states(task: str, kwargs: dict) -> None:
    """Coincident agents, held treasures and dead treasures are observed as mpe2 does."""
    n_envs = 4
    vec = BatchedEnv(task, n_envs, 1, backend="vector", **kwargs)
    vec.reset()
    backend = vec._backend
    rng = np.random.default_rng(3)
    backend.vel[:] = rng.normal(size=backend.vel.shape)
    backend.pos[:, 0] = backend.pos[:, -1]  # first and last agent coincide
    backend.pos[:, 1] = backend.pos[:, 2]
    if task == "treasure":
        backend.holding[:] = rng.integers(-1, kwargs["banks"], backend.holding.shape)
        dead = rng.random(backend.alive.shape) < 0.4
        backend.alive[dead] = False
        backend.tpos[dead] = -999.0
    obs = backend._observe()
    snap = vec.snapshot()
    for b in range(n_envs):
        env = make_env(task, **kwargs)
        env.reset(seed=0)
        _load(env.unwrapped.world, snap, b)
        for q, name in enumerate(env.possible_agents):
            _assert_same_observation(obs[q][b], env.unwrapped.observe(name), task, kwargs, q)
