"""The two tasks in PettingZoo's registry: made there, they are the env server's own envs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import env_server
from env_server import TASK_IDS, make_env

registration = pytest.importorskip(
    "pettingzoo.env_registry.registration", reason="PettingZoo < 1.28 has no registry"
)


@pytest.mark.parametrize(
    ("task", "kwargs"), [("navigation", {"n_agents": 3}), ("treasure", {"hunters": 3, "banks": 1})]
)
def test_registry_makes_the_same_env_as_make_env(task, kwargs):
    import pettingzoo

    ours = make_env(task, **kwargs)
    made = pettingzoo.make("parallel", TASK_IDS[task], **kwargs)
    obs_a, _ = ours.reset(seed=3)
    obs_b, _ = made.reset(seed=3)
    assert list(obs_a) == list(obs_b)
    for name in obs_a:
        np.testing.assert_array_equal(obs_a[name], obs_b[name])
    rng = np.random.default_rng(0)
    for _ in range(10):  # step for step: observations, rewards, terminations, truncations
        actions = {name: int(rng.integers(made.action_space(name).n)) for name in made.agents}
        step_a, step_b = ours.step(actions), made.step(actions)
        for a, b in zip(step_a, step_b, strict=True):
            assert a.keys() == b.keys()
            for name in a:
                np.testing.assert_array_equal(a[name], b[name])


def test_registry_default_episode_length_is_t_and_can_be_overridden():
    import pettingzoo

    env_id = TASK_IDS["navigation"]
    for max_cycles, want in ((None, 100), (7, 7)):
        extra = {} if max_cycles is None else {"max_cycles": max_cycles}
        env = pettingzoo.make("parallel", env_id, n_agents=2, **extra)
        env.reset(seed=0)
        steps = 0
        while env.agents and steps < 200:
            env.step({name: 0 for name in env.agents})
            steps += 1
        assert steps == want
    aec = pettingzoo.make("aec", env_id, n_agents=2)
    aec.reset(seed=0)
    assert aec.agents == ["agent_0", "agent_1"]


def test_registering_again_changes_nothing_and_warns_nothing():
    before = dict(registration.parallel_registry)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert env_server.register_tasks() == []
    assert registration.parallel_registry == before
    assert set(TASK_IDS.values()) <= set(registration.aec_registry)
