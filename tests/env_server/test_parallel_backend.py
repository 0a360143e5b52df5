"""The generic batched stepper over any PettingZoo ParallelEnv (``--env``)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from fake_envs import relay
from mpe2.simple_speaker_listener import simple_speaker_listener

from env_server import BatchedEnv, EnvSpecError, copy_seed, inspect_env
from env_server.batched import FACTORY
from run_contract.spaces import ActionSpace

SPEC = "tests.env_server.fake_envs:"


def test_spaces_are_read_off_one_copy():
    spaces = inspect_env(SPEC + "relay")
    assert [s.name for s in spaces] == ["a", "b"]
    assert [s.obs_dim for s in spaces] == [3, 2]
    assert [s.action for s in spaces] == [ActionSpace.discrete(3), ActionSpace.discrete(4)]
    assert inspect_env(SPEC + "relay_aec") == spaces  # an AEC env is converted
    real = inspect_env("mpe2.simple_speaker_listener.simple_speaker_listener:parallel_env")
    assert [(s.obs_dim, s.action.size) for s in real] == [(3, 3), (11, 5)]


@pytest.mark.parametrize(
    ("factory", "message"),
    [
        ("image_relay", r"Box of shape \(2, 2, 3\).*supersuit.flatten_v0"),
        ("dict_relay", r"observes a Dict space.*flatten"),
        ("multidiscrete_relay", r"MultiDiscrete.*supported are Discrete"),
        ("shifted_relay", r"must start at 0, not 1"),
        ("not_an_env", r"returned a object, not a pettingzoo ParallelEnv"),
        ("NOT_CALLABLE", r"is not callable"),
        ("nothing", r"has no attribute 'nothing'"),
    ],
)
def test_what_cannot_be_trained_is_refused_with_the_reason(factory, message):
    with pytest.raises(EnvSpecError, match=message):
        inspect_env(SPEC + factory)


def test_bad_specs_and_keywords_are_refused():
    with pytest.raises(EnvSpecError, match="cannot import 'no_such_package.envs'"):
        inspect_env("no_such_package.envs:make")
    with pytest.raises(EnvSpecError, match="expected 'package.module:callable'"):
        inspect_env("tests.env_server.fake_envs")
    with pytest.raises(EnvSpecError, match=r"called with \{'bogus': 1\}"):
        inspect_env(SPEC + "relay", bogus=1)


def test_an_agent_absent_after_reset_is_refused():
    env = BatchedEnv(SPEC + "late_relay", 2, 0, FACTORY)
    with pytest.raises(EnvSpecError, match=r"agents \['a'\] have no observation after reset"):
        env.reset()


def test_batched_copies_equal_envs_stepped_by_hand():
    """Seeds, agent order, reward columns, per-agent flags and resets, against B envs."""
    n_envs, seed, steps = 3, 11, 12
    env = BatchedEnv(SPEC + "relay", n_envs, seed, FACTORY, max_cycles=4)
    refs = [relay(max_cycles=4) for _ in range(n_envs)]
    obs = env.reset()
    ref_obs = [r.reset(seed=copy_seed(seed, b))[0] for b, r in enumerate(refs)]
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        for b in range(n_envs):
            assert np.array_equal(obs[0][b], ref_obs[b]["a"])
            assert np.array_equal(obs[1][b], ref_obs[b]["b"])
        acts = np.stack([rng.integers(0, 3, n_envs), rng.integers(0, 4, n_envs)], axis=1)
        res = env.step(acts)
        for b, r in enumerate(refs):
            o, rew, term, trunc, _ = r.step({"a": acts[b, 0], "b": acts[b, 1]})
            assert res.rewards[b].tolist() == pytest.approx([rew["a"], rew["b"]])
            assert res.truncated[b].tolist() == [trunc["a"], trunc["b"]]
            assert np.array_equal(res.final_obs[1][b], o["b"])
            ref_obs[b] = r.reset()[0] if not r.agents else o
        ends += int(res.ended.sum())
        obs = res.obs
    assert ends == n_envs * (steps // 4)


def test_one_agent_terminating_ends_the_copy_for_the_team():
    """a dies at step 2 of 5: a is terminated, b truncated (it bootstraps), and the copy is
    reset for both."""
    env = BatchedEnv(SPEC + "relay", 2, 0, FACTORY, max_cycles=5, a_dies_at=2)
    env.reset()
    first = env.step(np.zeros((2, 2), dtype=np.int64))
    assert not first.ended.any() and not first.terminated.any() and not first.truncated.any()
    res = env.step(np.ones((2, 2), dtype=np.int64))
    assert res.ended.all()
    assert res.terminated[:, 0].all() and not res.terminated[:, 1].any()
    assert res.truncated[:, 1].all() and not res.truncated[:, 0].any()
    assert not any(np.array_equal(o, f) for o, f in zip(res.obs, res.final_obs, strict=True))
    # both agents act again in the reset copies
    assert not env.step(np.ones((2, 2), dtype=np.int64)).ended.any()


def test_out_of_range_actions_of_a_smaller_action_space_are_refused():
    env = BatchedEnv(SPEC + "relay", 2, 0, FACTORY)
    env.reset()
    with pytest.raises(ValueError, match="out of range"):
        env.step(np.array([[3, 0], [0, 0]]))  # a has 3 actions: 0..2
    env.step(np.array([[2, 3], [0, 0]]))


def test_a_real_heterogeneous_env_equals_its_own_loop():
    """mpe2 speaker-listener (3 and 5 actions, 3 and 11 observations) through the stepper."""
    n_envs, seed = 2, 5
    spec = "mpe2.simple_speaker_listener.simple_speaker_listener:parallel_env"
    env = BatchedEnv(spec, n_envs, seed, FACTORY, max_cycles=6)
    refs = [simple_speaker_listener.parallel_env(max_cycles=6) for _ in range(n_envs)]
    obs = env.reset()
    ref_obs = [r.reset(seed=copy_seed(seed, b))[0] for b, r in enumerate(refs)]
    rng = np.random.default_rng(1)
    for _ in range(8):
        for b in range(n_envs):
            for q, name in enumerate(env.agent_names):
                np.testing.assert_array_equal(obs[q][b], ref_obs[b][name])
        acts = np.stack([rng.integers(0, 3, n_envs), rng.integers(0, 5, n_envs)], axis=1)
        res = env.step(acts)
        for b, r in enumerate(refs):
            o, rew, *_ = r.step(dict(zip(env.agent_names, map(int, acts[b]), strict=True)))
            np.testing.assert_allclose(res.rewards[b], [rew[n] for n in env.agent_names])
            ref_obs[b] = r.reset()[0] if not r.agents else o
        obs = res.obs


def test_snapshot_and_render_need_a_paper_task():
    env = BatchedEnv(SPEC + "relay", 1, 0, FACTORY)
    env.reset()
    with pytest.raises(NotImplementedError, match="paper's tasks"):
        env.snapshot()


def test_box_actions_are_clipped_to_the_box_and_stepped():
    """mpe2's continuous navigation: Box(0, 1, (5,)) per agent; a float (B, N, d) joint action
    reaches each env clipped, as the env's own step of the clipped action would move it."""
    spec = "mpe2.simple_spread.simple_spread:parallel_env"
    kwargs = {"N": 2, "max_cycles": 5, "continuous_actions": True}
    (space, _) = inspect_env(spec, **kwargs)[:2]
    assert space.action == ActionSpace.box([0.0] * 5, [1.0] * 5)
    env = BatchedEnv(spec, 2, 3, FACTORY, **kwargs)
    ref = BatchedEnv(spec, 2, 3, FACTORY, **kwargs)
    env.reset(), ref.reset()
    wild = np.random.default_rng(0).normal(0, 2, (2, 2, 5)).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the env gets an action inside its own Box, float32
        got = env.step(wild)
    want = ref.step(np.clip(wild, 0, 1))
    for a, b in zip(got.obs, want.obs, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(got.obs[0], env.reset()[0])  # it moved
    with pytest.raises(ValueError, match="floats of shape"):
        env.step(np.zeros((2, 2), dtype=np.int64))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full((2, 2, 5), np.nan, dtype=np.float32))
