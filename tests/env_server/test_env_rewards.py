"""Rewards recomputed independently from the world state equal what the envs return."""

from __future__ import annotations

import numpy as np
import pytest
from env_helpers import (
    greedy_nav_actions,
    greedy_treasure_actions,
    nav_paper_rewards,
    treasure_events,
    treasure_paper_rewards,
    world_state,
)

from env_server import BatchedEnv, make_env

STAY = 0


def _place(world, agent_pos, landmark_pos=None) -> None:
    """Put agents (and landmarks) at given positions with zero velocity."""
    for agent, p in zip(world.agents, agent_pos, strict=True):
        agent.state.p_pos = np.array(p, dtype=float)
        agent.state.p_vel = np.zeros(2)
    if landmark_pos is not None:
        for lm, p in zip(world.landmarks, landmark_pos, strict=True):
            lm.state.p_pos = np.array(p, dtype=float)


def _stay(env) -> dict:
    _, rewards, _, _, _ = env.step({a: STAY for a in env.agents})
    return rewards


def _as_list(env, rewards: dict) -> list:
    return [rewards[a] for a in env.possible_agents]


# ---------------------------------------------------------------- navigation, scripted


def _nav_env(n: int = 3):
    env = make_env("navigation", n_agents=n)
    env.reset(seed=0)
    return env, env.unwrapped.world


def test_nav_forced_collision() -> None:
    env, world = _nav_env()
    _place(world, [[0.0, 0.0], [0.1, 0.0], [0.9, 0.9]], [[-0.5, 0.5], [0.5, -0.5], [0.0, 0.9]])
    before = world_state(world)["agent_pos"]
    got = _as_list(env, _stay(env))
    after = world_state(world)
    np.testing.assert_allclose(after["agent_pos"], before)  # zero velocity: no motion yet
    expected = nav_paper_rewards(after["agent_pos"], after["landmark_pos"], world.agents[0].size)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert got[1] == -1.0 and got[2] == 0.0  # only agent 0 sees coverage
    assert got[0] < -1.0


def test_nav_three_way_collision_and_far_agents() -> None:
    env, world = _nav_env(6)
    pos = [[0.0, 0.0], [0.05, 0.0], [0.0, 0.05], [0.9, 0.9], [-0.9, 0.9], [0.9, -0.9]]
    _place(world, pos)
    got = _as_list(env, _stay(env))
    after = world_state(world)
    expected = nav_paper_rewards(after["agent_pos"], after["landmark_pos"], world.agents[0].size)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert got[1:] == [-2.0, -2.0, 0.0, 0.0, 0.0]


def test_nav_agents_on_landmarks() -> None:
    env, world = _nav_env()
    spots = [[-0.6, 0.0], [0.0, 0.6], [0.6, 0.0]]
    _place(world, spots, spots)
    got = _as_list(env, _stay(env))
    assert got == [0.0, 0.0, 0.0]  # full coverage, no collisions
    _place(world, [[-0.6, 0.0], [0.0, 0.6], [0.6, 0.3]], spots)
    got = _as_list(env, _stay(env))
    after = world_state(world)
    expected = nav_paper_rewards(after["agent_pos"], after["landmark_pos"], world.agents[0].size)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert got[0] == pytest.approx(-0.3) and got[1:] == [0.0, 0.0]


# ---------------------------------------------------------------- treasure, scripted


def _treasure_env():
    env = make_env("treasure", hunters=6, banks=2)
    env.reset(seed=0)
    world = env.unwrapped.world
    # Hunters on a wide grid, banks in corners, treasures far from everyone.
    grid = [[-0.8, 0.8], [-0.3, 0.8], [0.2, 0.8], [0.7, 0.8], [-0.8, 0.3], [-0.3, 0.3]]
    _place(world, grid + [[0.8, -0.8], [-0.8, -0.8]])
    for i, lm in enumerate(world.landmarks):
        lm.state.p_pos = np.array([0.1 + 0.12 * i, -0.3])
        lm.alive = True
    return env, world


def _check_treasure_step(env, world) -> tuple[list, tuple[int, int]]:
    before = world_state(world)
    got = _as_list(env, _stay(env))
    after = world_state(world)
    expected = treasure_paper_rewards(before, after, world.agents[0].size)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    return got, treasure_events(before, after)


def test_treasure_pickup() -> None:
    env, world = _treasure_env()
    world.agents[2].state.p_pos = world.landmarks[3].state.p_pos + 0.01
    kind = world.landmarks[3].type
    got, events = _check_treasure_step(env, world)
    assert events == (1, 0)
    assert world.agents[2].holding == kind and not world.landmarks[3].alive
    assert got[:6] == [0.0] * 6 and got[6] == got[7] and got[6] > 4.0


def test_treasure_deposit() -> None:
    env, world = _treasure_env()
    world.agents[1].holding = 1
    world.agents[1].state.p_pos = world.agents[7].state.p_pos + 0.05  # bank_1 accepts 1
    world.agents[4].holding = 0
    world.agents[4].state.p_pos = world.agents[7].state.p_pos - 0.05  # wrong bank
    got, events = _check_treasure_step(env, world)
    assert events == (0, 1)
    assert world.agents[1].holding is None and world.agents[4].holding == 0
    assert got[6] > 4.0


def test_treasure_pickup_and_deposit_same_step() -> None:
    env, world = _treasure_env()
    lm = world.landmarks[0]
    bank = world.agents[6 + lm.type]
    bank.state.p_pos = lm.state.p_pos + np.array([0.0, 0.06])
    world.agents[0].state.p_pos = lm.state.p_pos + np.array([0.0, 0.02])
    got, events = _check_treasure_step(env, world)
    assert events == (1, 1) and world.agents[0].holding is None
    assert got[6] > 9.0


def test_treasure_hunter_collisions() -> None:
    env, world = _treasure_env()
    for h in (0, 1, 2):
        world.agents[h].state.p_pos = np.array([0.5, 0.5]) + 0.01 * h
    world.agents[3].state.p_pos = world.agents[6].state.p_pos.copy()  # a bank is no hunter
    got, events = _check_treasure_step(env, world)
    assert events == (0, 0)
    assert got[:4] == [-10.0, -10.0, -10.0, 0.0]


# ---------------------------------------------------------------- random rollouts


@pytest.mark.parametrize("n", [3, 6])
def test_nav_rollout_rewards(n: int) -> None:
    env = make_env("navigation", n_agents=n, max_cycles=60)
    env.reset(seed=11)
    world = env.unwrapped.world
    rng = np.random.default_rng(1)
    collisions = 0
    while env.agents:
        snap = {k: v[None] for k, v in world_state(world).items()}
        acts = greedy_nav_actions(snap, rng)[0]
        _, rew, _, _, _ = env.step(dict(zip(env.possible_agents, acts.tolist(), strict=True)))
        s = world_state(world)
        expected = nav_paper_rewards(s["agent_pos"], s["landmark_pos"], world.agents[0].size)
        np.testing.assert_allclose(_as_list(env, rew), expected, atol=1e-9)
        collisions += sum(r < 0 for r in _as_list(env, rew)[1:])
    assert collisions > 0  # the rollout exercised the collision term


def test_treasure_rollout_rewards() -> None:
    env = make_env("treasure", hunters=6, banks=2, max_cycles=100)
    env.reset(seed=4)
    world = env.unwrapped.world
    rng = np.random.default_rng(2)
    n_events = np.zeros(2, dtype=int)
    while env.agents:
        before = world_state(world)
        acts = greedy_treasure_actions({k: v[None] for k, v in before.items()}, rng)[0]
        _, rew, _, _, _ = env.step(dict(zip(env.possible_agents, acts.tolist(), strict=True)))
        after = world_state(world)
        expected = treasure_paper_rewards(before, after, world.agents[0].size)
        np.testing.assert_allclose(_as_list(env, rew), expected, atol=1e-9)
        n_events += treasure_events(before, after)
    assert n_events.min() > 0  # pickups and deposits both happened


@pytest.mark.parametrize(
    ("task", "kwargs"),
    [("navigation", {"n_agents": 3}), ("treasure", {"hunters": 6, "banks": 2})],
)
def test_vector_rollout_rewards(task: str, kwargs: dict) -> None:
    """The vectorised stepper's rewards also match the formulas, on every copy."""
    env = BatchedEnv(task, n_envs=6, seed=8, backend="vector", max_cycles=50, **kwargs)
    env.reset()
    rng = np.random.default_rng(3)
    greedy = greedy_nav_actions if task == "navigation" else greedy_treasure_actions
    radius = env._backend.physics.size[0]
    events = 0
    for _ in range(120):
        before = env.snapshot()
        res = env.step(greedy(before, rng))
        after = env.snapshot()
        for b in np.flatnonzero(~res.ended):  # ended copies were reset already
            pre = {k: v[b] for k, v in before.items()}
            post = {k: v[b] for k, v in after.items()}
            if task == "navigation":
                expected = nav_paper_rewards(post["agent_pos"], post["landmark_pos"], radius)
                events += int(res.rewards[b, 1:].min() < 0)
            else:
                expected = treasure_paper_rewards(pre, post, radius)
                events += sum(treasure_events(pre, post))
            np.testing.assert_allclose(res.rewards[b], expected, rtol=1e-6, atol=1e-5)
    assert events > 0
