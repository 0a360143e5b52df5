"""The batched stepper equals B independent environments stepped one by one."""

from __future__ import annotations

import numpy as np
import pytest
from env_helpers import greedy_nav_actions, greedy_treasure_actions
from PIL import Image

from env_server import BatchedEnv, copy_seed, make_env, save_gif, save_png

CASES = [
    ("navigation", {"n_agents": 3}),
    ("navigation", {"n_agents": 6, "reward_mode": "shared"}),
    ("treasure", {"hunters": 6, "banks": 2}),
    ("treasure", {"hunters": 6, "banks": 2, "reward_mode": "shared"}),
]


def _reference(task, kwargs, n_envs, seed, max_cycles, actions):
    """Independent envs stepped one by one, reset by hand: per step (obs, rew, final, done)."""
    envs = [make_env(task, max_cycles=max_cycles, **kwargs) for _ in range(n_envs)]
    names = envs[0].possible_agents
    obs = [env.reset(seed=copy_seed(seed, b))[0] for b, env in enumerate(envs)]
    out = [([np.stack([o[a] for o in obs]) for a in names], None, None, None)]
    for acts in actions:
        rewards, finals, dones = [], [], []
        for b, env in enumerate(envs):
            o, r, _, trunc, _ = env.step(dict(zip(names, acts[b].tolist(), strict=True)))
            rewards.append([r[a] for a in names])
            finals.append(o)
            dones.append(all(trunc.values()))
            obs[b] = env.reset()[0] if dones[-1] else o
        stack = [np.stack([o[a] for o in obs]) for a in names]
        final = [np.stack([o[a] for o in finals]) for a in names]
        out.append((stack, np.array(rewards), final, np.array(dones)))
    return out


def _policy(task: str, env: BatchedEnv, rng: np.random.Generator) -> np.ndarray:
    greedy = greedy_nav_actions if task == "navigation" else greedy_treasure_actions
    return greedy(env.snapshot(), rng)


@pytest.mark.parametrize("backend", ["vector", "mpe2"])
@pytest.mark.parametrize(("task", "kwargs"), CASES)
def test_batched_equals_independent_envs(task: str, kwargs: dict, backend: str) -> None:
    n_envs, seed, max_cycles, n_steps = 3, 123, 15, 35
    env = BatchedEnv(task, n_envs, seed, backend=backend, max_cycles=max_cycles, **kwargs)
    obs0 = env.reset()
    rng = np.random.default_rng(9)
    actions, results = [], []
    for _ in range(n_steps):
        actions.append(_policy(task, env, rng))
        results.append(env.step(actions[-1]))
    ref = _reference(task, kwargs, n_envs, seed, max_cycles, actions)
    tol = {"atol": 1e-6, "rtol": 0} if backend == "vector" else {"atol": 0, "rtol": 0}
    for q in range(env.n_agents):
        np.testing.assert_allclose(obs0[q], ref[0][0][q], **tol)
    for res, (obs, rew, final, done) in zip(results, ref[1:], strict=True):
        rew_tol = {"atol": 1e-5, "rtol": 0} if backend == "vector" else tol
        assert res.rewards.dtype == np.float32
        np.testing.assert_allclose(res.rewards, rew.astype(np.float32), **rew_tol)
        assert (res.truncated == done[:, None]).all() and not res.terminated.any()
        assert (res.ended == done).all()
        for q in range(env.n_agents):
            assert res.obs[q].dtype == np.float32 and res.obs[q].shape == (n_envs, env.obs_dims[q])
            np.testing.assert_allclose(res.obs[q], obs[q], **tol)
            np.testing.assert_allclose(res.final_obs[q], final[q], **tol)
    assert sum(r.truncated.all() for r in results) == n_steps // max_cycles


@pytest.mark.parametrize("backend", ["vector", "mpe2"])
def test_interface_attributes(backend: str) -> None:
    env = BatchedEnv("treasure", 2, 0, backend=backend, hunters=3, banks=2)
    assert env.n_agents == 5 and env.max_cycles == 100
    assert env.agent_names == ["hunter_0", "hunter_1", "hunter_2", "bank_0", "bank_1"]
    ref = make_env("treasure", hunters=3, banks=2)
    assert env.obs_dims == [ref.observation_space(a).shape[0] for a in ref.possible_agents]
    assert env.n_actions == [5] * 5
    with pytest.raises(RuntimeError):
        env.step(np.zeros((2, 5), dtype=int))
    env.reset()
    with pytest.raises(ValueError):
        env.step(np.zeros((3, 5), dtype=int))
    with pytest.raises(ValueError):
        env.step(np.full((2, 5), 5))


@pytest.mark.parametrize("task", ["navigation", "treasure"])
def test_determinism_and_seeding(task: str) -> None:
    def rollout(seed, reseed=None):
        env = BatchedEnv(task, 4, seed)
        first = env.reset(seed=reseed)
        acts = np.random.default_rng(0).integers(0, 5, (30, 4, env.n_agents))
        steps = [env.step(a) for a in acts]
        return first, np.stack([s.rewards for s in steps]), np.concatenate(steps[-1].obs, 1)

    a, b, c = rollout(1), rollout(1), rollout(2)
    for x, y in zip(a[0], b[0], strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert not np.array_equal(a[2], c[2])
    d = rollout(2, reseed=1)  # reset(seed) overrides the constructor's seed
    np.testing.assert_array_equal(a[1], d[1])
    # Copies differ from each other.
    assert not np.array_equal(a[0][0][0], a[0][0][1])


def test_reset_without_seed_continues() -> None:
    env = BatchedEnv("navigation", 2, 7)
    first = env.reset()
    second = env.reset()
    again = env.reset(seed=7)
    np.testing.assert_array_equal(first[0], again[0])
    assert not np.array_equal(first[0], second[0])
    ref = make_env("navigation")
    ref.reset(seed=copy_seed(7, 1))
    cont, _ = ref.reset()
    np.testing.assert_allclose(second[0][1], cont["agent_0"], atol=1e-6)


def test_final_obs_at_episode_end() -> None:
    env = BatchedEnv("navigation", 2, 3, max_cycles=4)
    env.reset()
    for t in range(4):
        res = env.step(np.ones((2, 3), dtype=int))
        same = all(np.array_equal(o, f) for o, f in zip(res.obs, res.final_obs, strict=True))
        assert same == (t < 3)
        assert res.truncated.all() == (t == 3)
    # After the reset velocities are zero again; before it they were not.
    assert np.all(res.obs[0][:, :2] == 0) and np.all(res.final_obs[0][:, 0] != 0)


@pytest.mark.parametrize("task", ["navigation", "treasure"])
def test_render_png_gif(task: str, tmp_path) -> None:
    vec = BatchedEnv(task, 2, 5, backend="vector")
    ref = BatchedEnv(task, 2, 5, backend="mpe2")
    vec.reset()
    ref.reset()
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(12):
        acts = _policy(task, vec, rng)
        vec.step(acts)
        ref.step(acts)
        frames.append(vec.render_rgb(1))
    assert frames[0].shape == (700, 700, 3) and frames[0].dtype == np.uint8
    np.testing.assert_array_equal(frames[-1], ref.render_rgb(1))  # same picture as mpe2's
    assert not np.array_equal(frames[0], frames[-1])
    png = save_png(frames[-1], tmp_path / "frame.png")
    np.testing.assert_array_equal(np.asarray(Image.open(png).convert("RGB")), frames[-1])
    gif = save_gif(frames, tmp_path / "episode.gif")
    with Image.open(gif) as im:
        assert im.n_frames == len(frames) and im.size == (700, 700)
    with pytest.raises(IndexError):
        vec.render_rgb(2)


@pytest.mark.parametrize(("task", "kwargs"), CASES[::2])
def test_copies_split_over_envs_keep_their_trajectories(task: str, kwargs: dict) -> None:
    """first_copy: copies 0..5 of one batch equal copies 0..2 and 3..5 of two (the chunked
    rollout relies on it), through auto-resets and a reseed."""
    whole = BatchedEnv(task, 6, 11, max_cycles=7, **kwargs)
    parts = [BatchedEnv(task, 3, 11, max_cycles=7, first_copy=f, **kwargs) for f in (0, 3)]
    rng = np.random.default_rng(4)
    for seed in (None, 23):
        got = [np.concatenate(x, 0) for x in zip(*(p.reset(seed) for p in parts), strict=True)]
        for x, y in zip(whole.reset(seed), got, strict=True):
            np.testing.assert_array_equal(x, y)
        for _ in range(20):
            acts = rng.integers(0, min(whole.n_actions), (6, whole.n_agents))
            ref, split = (
                whole.step(acts),
                [p.step(acts[3 * i : 3 * i + 3]) for i, p in enumerate(parts)],
            )
            np.testing.assert_array_equal(ref.rewards, np.concatenate([s.rewards for s in split]))
            np.testing.assert_array_equal(
                ref.truncated, np.concatenate([s.truncated for s in split])
            )
            for q in range(whole.n_agents):
                np.testing.assert_array_equal(ref.obs[q], np.concatenate([s.obs[q] for s in split]))
                np.testing.assert_array_equal(
                    ref.final_obs[q], np.concatenate([s.final_obs[q] for s in split])
                )
    # the offset matters: a second env without it repeats copies 0..2
    shifted = BatchedEnv(task, 3, 11, max_cycles=7, **kwargs).reset(23)[0]
    assert not np.array_equal(shifted, parts[1].reset(23)[0])
    with pytest.raises(ValueError, match="first_copy"):
        BatchedEnv(task, 3, 11, first_copy=-1, **kwargs)
