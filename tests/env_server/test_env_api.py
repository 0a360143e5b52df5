"""PettingZoo API conformance, seeding, layouts and sizes of the two tasks."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from env_server import make_env, make_raw_env, navigation_obs_dim, treasure_obs_dims

CASES = [
    ("navigation", {"n_agents": 3}),
    ("navigation", {"n_agents": 6, "reward_mode": "shared"}),
    ("treasure", {"hunters": 6, "banks": 2}),
    ("treasure", {"hunters": 3, "banks": 2, "reward_mode": "shared", "max_cycles": 30}),
]


@pytest.mark.parametrize(("task", "kwargs"), CASES)
def test_parallel_api(task: str, kwargs: dict) -> None:
    parallel_api_test(make_env(task, **kwargs), num_cycles=150)


@pytest.mark.parametrize(("task", "kwargs"), CASES[:1] + CASES[2:3])
def test_parallel_seed(task: str, kwargs: dict) -> None:
    parallel_seed_test(lambda: make_env(task, **kwargs), num_cycles=120)


@pytest.mark.parametrize("n", [3, 6])
def test_navigation_layout(n: int) -> None:
    env = make_env("navigation", n_agents=n)
    obs, _ = env.reset(seed=5)
    assert env.possible_agents == [f"agent_{i}" for i in range(n)]
    world = env.unwrapped.world
    for q, name in enumerate(env.possible_agents):
        assert env.action_space(name).n == 5
        assert env.observation_space(name).shape == (navigation_obs_dim(n),)
        assert obs[name].shape == (4 * n + 2,) and obs[name].dtype == np.float32
        me = world.agents[q].state
        expected = [me.p_vel, me.p_pos]
        expected += [lm.state.p_pos - me.p_pos for lm in world.landmarks]
        expected += [a.state.p_pos - me.p_pos for j, a in enumerate(world.agents) if j != q]
        np.testing.assert_allclose(obs[name], np.concatenate(expected), atol=1e-6)
    assert navigation_obs_dim(3) == 14


def test_treasure_layout() -> None:
    env = make_env("treasure", hunters=6, banks=2)
    obs, _ = env.reset(seed=2)
    names = [f"hunter_{i}" for i in range(6)] + ["bank_0", "bank_1"]
    assert env.possible_agents == names
    dims = [obs[a].shape[0] for a in names]
    assert dims == treasure_obs_dims(6, 2, 6)
    assert dims == [env.observation_space(a).shape[0] for a in names]
    assert all(env.action_space(a).n == 5 for a in names)
    world = env.unwrapped.world
    for q, name in enumerate(names):  # own position and velocity come first
        np.testing.assert_allclose(obs[name][:2], world.agents[q].state.p_pos, atol=1e-6)
        np.testing.assert_allclose(obs[name][2:4], world.agents[q].state.p_vel, atol=1e-6)
    assert [a.d_i for a in world.agents[6:]] == [0, 1]


def test_episode_length_is_truncation() -> None:
    env = make_env("navigation", max_cycles=7)
    env.reset(seed=0)
    for t in range(7):
        _, _, term, trunc, _ = env.step({a: 0 for a in env.agents})
        assert not any(term.values())
        assert all(trunc.values()) == (t == 6)
    assert env.agents == []


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        make_env("navigation", reward_mode="team")
    with pytest.raises(ValueError):
        make_env("soccer")
    with pytest.raises(TypeError, match=r"unknown treasure arguments: \['n_agents'\]"):
        make_env("treasure", n_agents=3)
    with pytest.raises(TypeError, match=r"unknown navigation arguments: \['banks', 'hunters'\]"):
        make_env("navigation", hunters=6, banks=2)


def test_every_documented_argument_is_accepted() -> None:
    """The arguments make_raw_env's docstring names build the env, none refused as unknown."""
    nav = make_raw_env(
        "navigation",
        n_agents=4,
        reward_mode="paper",
        max_cycles=5,
        render_mode=None,
        local_ratio=0.5,
        dynamic_rescaling=True,
    )
    assert len(nav.world.agents) == 4 and nav.max_cycles == 5
    treasure = make_raw_env(
        "treasure",
        hunters=3,
        banks=1,
        treasures=2,
        reward_mode="paper",
        max_cycles=5,
        render_mode=None,
        dynamic_rescaling=True,
    )
    assert len(treasure.world.agents) == 4 and treasure.max_cycles == 5
