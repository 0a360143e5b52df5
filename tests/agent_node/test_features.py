"""Own-observation history features (agent_node/features.py, CriticConfig.history,
NetworkConfig.policy_history): the feature map against a plain loop over episodes, episode
boundaries inside an iteration, acting on chunks of the episodes, the wiring in `Agent`
(what the policy acts on, what the critic is fitted and evaluated on, GAE at episode ends),
and short in-process runs of every mode."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from agent_node import inprocess
from agent_node.features import History, next_frames, push, rollout_frames, start_frames
from agent_node.steps import learner_input, make_learners, run_obs_dims
from env_server import BatchedEnv
from run_contract.config import RunConfig
from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig

from .conftest import default_dtype

KINDS = [("none", 4), ("diff", 4), ("stack", 2), ("stack", 3)]


@pytest.fixture(autouse=True)
def _float32():
    with default_dtype(torch.float32):
        yield


# ---------------------------------------------------------------- an independent reference


def reference_feature(kind: str, k: int, episode: list[np.ndarray]) -> np.ndarray:
    """The features of the last observation of `episode` (its observations so far, in order)."""
    now = episode[-1]
    if kind == "none":
        return now
    if kind == "diff":
        before = episode[-2] if len(episode) >= 2 else now
        return np.concatenate([now, now - before])
    return np.concatenate([episode[-1 - i] if i < len(episode) else episode[0] for i in range(k)])


def reference_rollout(kind, k, obs, ends, next_obs):
    """Row by row, step by step: (T, B, F) features of o_t and of o_{t+1}."""
    steps, rows = ends.shape
    feats = [[None] * rows for _ in range(steps)]
    nexts = [[None] * rows for _ in range(steps)]
    for b in range(rows):
        episode: list[np.ndarray] = []
        for t in range(steps):
            episode.append(obs[t, b])
            feats[t][b] = reference_feature(kind, k, episode)
            nexts[t][b] = reference_feature(kind, k, [*episode, next_obs[t, b]])
            if ends[t, b]:
                episode = []
    return np.array(feats), np.array(nexts)


def random_stream(seed=0, steps=9, rows=5, dim=3):
    """Observations with episode ends at different steps per row: row 0 none, row 1 at 2 and 3
    (a one-step episode), row 2 at 0, row 3 at the last step, row 4 at 4, further rows at
    random. next_obs differs from the next step's obs where an episode ended (final vs reset
    observation)."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((steps, rows, dim)).astype(np.float32)
    ends = rng.random((steps, rows)) < 0.3
    ends[:, :5] = False
    ends[[2, 3], 1] = True
    ends[0, 2] = ends[steps - 1, 3] = ends[4, 4] = True
    next_obs = np.concatenate([obs[1:], rng.standard_normal((1, rows, dim))]).astype(np.float32)
    finals = rng.standard_normal((steps, rows, dim)).astype(np.float32)
    next_obs = np.where(ends[..., None], finals, next_obs)
    return obs, ends, next_obs


# ---------------------------------------------------------------- the feature map


def test_a_hand_computed_stream_with_an_end_inside_the_iteration():
    obs = np.array([1, 2, 4, 7, 11], dtype=np.float32).reshape(5, 1, 1)
    ends = np.array([0, 1, 0, 0, 0], dtype=bool).reshape(5, 1)
    next_obs = np.array([2, 3, 7, 11, 16], dtype=np.float32).reshape(5, 1, 1)  # 3: final obs
    feats, nexts = History("diff").rollout(obs, ends, next_obs)
    assert feats[:, 0].tolist() == [[1, 0], [2, 1], [4, 0], [7, 3], [11, 4]]
    assert nexts[:, 0].tolist() == [[2, 1], [3, 1], [7, 3], [11, 4], [16, 5]]
    feats, nexts = History("stack", 3).rollout(obs, ends, next_obs)
    assert feats[:, 0].tolist() == [[1, 1, 1], [2, 1, 1], [4, 4, 4], [7, 4, 4], [11, 7, 4]]
    assert nexts[:, 0].tolist() == [[2, 1, 1], [3, 2, 1], [7, 4, 4], [11, 7, 4], [16, 11, 7]]
    feats, nexts = History("none").rollout(obs, ends, next_obs)
    assert feats is obs and nexts is next_obs


@pytest.mark.parametrize(("kind", "k"), KINDS)
def test_rollout_features_equal_a_loop_over_episodes(kind, k):
    obs, ends, next_obs = random_stream()
    h = History(kind, k)
    feats, nexts = h.rollout(obs, ends, next_obs)
    want, want_next = reference_rollout(kind, k, obs, ends, next_obs)
    assert feats.shape == nexts.shape == (*ends.shape, h.dim(obs.shape[2]))
    np.testing.assert_array_equal(feats, want)
    np.testing.assert_array_equal(nexts, want_next)
    only, none = h.rollout(obs, ends)
    assert none is None
    np.testing.assert_array_equal(only, want)


def test_diff_is_zero_exactly_at_episode_starts():
    obs, ends, next_obs = random_stream(seed=1)
    feats, _ = History("diff").rollout(obs, ends, next_obs)
    dim = obs.shape[2]
    starts = np.concatenate([np.ones((1, ends.shape[1]), bool), ends[:-1]])
    assert starts[1:].any()  # boundaries inside the iteration
    assert (feats[..., dim:][starts] == 0).all()
    assert (feats[..., dim:][~starts] != 0).all()
    np.testing.assert_array_equal(feats[..., :dim], obs)


def test_frame_buffer_functions():
    obs = np.arange(6, dtype=np.float32).reshape(2, 3)
    frames = start_frames(obs, 3)
    assert frames.shape == (2, 3, 3) and (frames == obs[:, None, :]).all()
    new = np.full((2, 3), 9.0, np.float32)
    pushed = push(frames, new, np.array([False, True]))
    np.testing.assert_array_equal(pushed[0], [new[0], obs[0], obs[0]])
    np.testing.assert_array_equal(pushed[1], [new[1]] * 3)
    nxt = next_frames(rollout_frames(obs[None], np.zeros((1, 2), bool), 2), new[None])
    np.testing.assert_array_equal(nxt[0, :, 0], new)
    np.testing.assert_array_equal(nxt[0, :, 1], obs)
    assert History("none").dim(7) == 7 and History("diff").dim(7) == 14
    assert History("stack", 5).dim(7) == 35
    for bad in ({"kind": "delta"}, {"kind": "stack", "k": 1}):
        with pytest.raises(ValueError):
            History(**bad)


def env_stream(cfg: RunConfig, seed: int = 0):
    """A random-action navigation rollout recorded as `Rollout.add` records it, per agent."""
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    rng = np.random.default_rng(seed)
    obs = env.reset(seed=cfg.reset_seed(0))
    rec = {"obs": [], "ends": [], "next": []}
    for _ in range(cfg.steps):
        res = env.step(rng.integers(0, 5, (cfg.episodes, cfg.agents)))
        rec["obs"].append(obs)
        rec["ends"].append(res.ended)
        rec["next"].append(res.final_obs)
        obs = res.obs
    env.close()
    ends = np.stack(rec["ends"])
    per_agent = [
        (np.stack([o[q] for o in rec["obs"]]), ends, np.stack([o[q] for o in rec["next"]]))
        for q in range(cfg.agents)
    ]
    return per_agent


SHORT_EPISODES = RunConfig(episodes=4, steps=20, max_cycles=7, seed=2)
"""navigation episodes of 7 steps in a 20-step iteration: ends at steps 6 and 13."""


@pytest.mark.parametrize(("kind", "k"), KINDS)
def test_navigation_rollout_features_equal_the_loop(kind, k):
    obs, ends, next_obs = env_stream(SHORT_EPISODES)[1]
    assert ends[:-1].any(axis=0).all()  # every row ends an episode inside the iteration
    t, b = np.argwhere(ends[:-1])[0]
    assert not np.array_equal(next_obs[t, b], obs[t + 1, b])  # final vs reset observation
    feats, nexts = History(kind, k).rollout(obs, ends, next_obs)
    want, want_next = reference_rollout(kind, k, obs, ends, next_obs)
    np.testing.assert_array_equal(feats, want)
    np.testing.assert_array_equal(nexts, want_next)


# ---------------------------------------------------------------- acting


def history_cfg(policy=("stack", 3), critic=("diff", 4), **kw) -> RunConfig:
    base = dict(episodes=4, steps=20, max_cycles=7, seed=2, iterations=2)
    return RunConfig(
        **{**base, **kw},
        update=UpdateConfig(admm_activations=4),
        critic=CriticConfig(history=critic[0], history_frames=critic[1]),
        network=NetworkConfig(
            hidden=(16,), policy_history=policy[0], policy_history_frames=policy[1]
        ),
    )


@pytest.mark.parametrize("chunks", [2, 4])
@pytest.mark.parametrize(("kind", "k"), [("diff", 4), ("stack", 3)])
def test_acting_on_chunks_in_turn_equals_acting_on_the_whole_batch(kind, k, chunks):
    cfg = history_cfg(policy=(kind, k))
    obs, ends, next_obs = random_stream(seed=3, steps=9, rows=8, dim=run_obs_dims(cfg)[0])
    whole, chunked = make_learners(cfg)[0], make_learners(cfg)[0]
    want, _ = reference_rollout(kind, k, obs, ends, next_obs)
    bc = obs.shape[1] // chunks
    for t in range(obs.shape[0]):
        first = np.ones(obs.shape[1], bool) if t == 0 else ends[t - 1]
        got = whole.policy_input(obs[t], first)
        np.testing.assert_array_equal(got, want[t])
        parts = [
            chunked.policy_input(
                obs[t, c * bc : (c + 1) * bc], first[c * bc : (c + 1) * bc], c * bc
            )
            for c in range(chunks)
        ]
        np.testing.assert_array_equal(np.concatenate(parts), want[t])


def test_acting_needs_episode_starts_and_the_rows_seen_before():
    agent = make_learners(history_cfg())[0]
    obs = np.zeros((4, run_obs_dims(history_cfg())[0]), np.float32)
    with pytest.raises(ValueError, match="first"):
        agent.act(obs)
    with pytest.raises(RuntimeError, match=r"rows \[2, 3\]"):
        agent.act(obs[2:], np.zeros(2, bool), offset=2)
    agent.act(obs[:2], np.ones(2, bool))
    with pytest.raises(RuntimeError, match=r"rows \[2\]"):
        agent.act(obs[1:3], np.zeros(2, bool), offset=1)
    plain = make_learners(RunConfig(episodes=4, steps=5))[0]
    assert plain.policy_input(obs, np.zeros(4, bool)) is obs  # 'none': o_t itself


# ---------------------------------------------------------------- wiring in Agent


def reference_targets(rewards, values, next_values, terminated, ends, gamma, lam):
    """GAE value targets by a loop over rows and steps (the last step is an end)."""
    steps, rows = rewards.shape
    targets = np.zeros((steps, rows))
    for b in range(rows):
        running = 0.0
        for t in reversed(range(steps)):
            bootstrap = 0.0 if terminated[t, b] else gamma * next_values[t, b]
            delta = rewards[t, b] + bootstrap - values[t, b]
            carry = 0.0 if (ends[t, b] or t == steps - 1) else running
            running = delta + gamma * lam * carry
            targets[t, b] = running + values[t, b]
    return targets


@pytest.mark.parametrize("mode", ["matrpo", "independent", "centralized"])
def test_the_policy_acts_on_and_the_critic_is_fitted_on_their_features(mode, monkeypatch):
    cfg = history_cfg(mode=mode)
    agents = make_learners(cfg)
    raw_dim = sum(run_obs_dims(cfg)) if mode == "centralized" else run_obs_dims(cfg)[0]
    acted: dict[int, list[np.ndarray]] = {a.q: [] for a in agents}
    for agent in agents:
        assert agent.policy.obs_dim == 3 * raw_dim  # stack of 3
        assert agent.critic.body[0].in_features == 2 * raw_dim  # diff
        original = agent.policy_input

        def spy(obs, first=None, offset=0, original=original, q=agent.q):
            x = original(obs, first, offset)
            acted[q].append(x)
            return x

        monkeypatch.setattr(agent, "policy_input", spy)
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    inprocess.rollout(cfg, env, agents, 0)
    env.close()
    for agent in agents:
        r = agent.rollout
        raw, ends, next_raw = np.stack(r.obs), np.stack(r.ends), np.stack(r.next_obs)
        assert raw.shape[2] == raw_dim and ends[:-1].any()
        policy_want, _ = reference_rollout("stack", 3, raw, ends, next_raw)
        critic_want, critic_next = reference_rollout("diff", 4, raw, ends, next_raw)
        np.testing.assert_array_equal(np.stack(acted[agent.q]), policy_want)
        agent.prepare()
        batch = agent._batch
        flat = (-1, policy_want.shape[-1])
        np.testing.assert_array_equal(batch["obs"].numpy(), policy_want.reshape(flat))
        np.testing.assert_array_equal(
            batch["critic_obs"].numpy(), critic_want.reshape(-1, critic_want.shape[-1])
        )
        with torch.no_grad():
            values = agent.critic(torch.from_numpy(critic_want)).numpy()
            next_values = agent.critic(torch.from_numpy(critic_next)).numpy()
        want = reference_targets(
            np.stack(r.rewards), values, next_values, np.stack(r.terminated), ends,
            cfg.critic.gamma, cfg.critic.gae_lambda,
        )  # fmt: skip
        np.testing.assert_allclose(batch["targets"].numpy(), want.reshape(-1), atol=1e-5)
        # the value at an episode's end is that of its final observation with its history
        t, b = np.argwhere(ends[:-1])[0]
        assert not np.array_equal(critic_next[t, b], critic_want[t + 1, b])


def test_the_centralized_learner_takes_the_features_of_the_joint_observation():
    cfg = history_cfg(mode="centralized", policy=("diff", 4))
    agent = make_learners(cfg)[0]
    per_agent = env_stream(cfg)
    joint = [learner_input(agent, [per_agent[q][0][t] for q in range(cfg.agents)])
             for t in range(cfg.steps)]  # fmt: skip
    ends = per_agent[0][1]
    got = [
        agent.policy_input(joint[t], np.ones(cfg.episodes, bool) if t == 0 else ends[t - 1])
        for t in range(cfg.steps)
    ]
    dim = sum(run_obs_dims(cfg))
    want, _ = reference_rollout("diff", 4, np.stack(joint), ends, np.stack(joint))
    np.testing.assert_array_equal(np.stack(got), want)
    assert want.shape[-1] == 2 * dim


# ---------------------------------------------------------------- in-process runs


def thetas(agents):
    return [a.theta.clone() for a in agents]


@pytest.mark.parametrize("mode", ["matrpo", "independent", "centralized"])
def test_two_iterations_with_history_in_every_mode(mode):
    torch.set_num_threads(1)
    cfg = history_cfg(mode=mode)
    metrics: list[list[dict[str, float]]] = []
    agents = inprocess.train_inprocess(cfg, on_iteration=lambda r: metrics.append(r.agent_metrics))
    again = inprocess.train_inprocess(cfg)
    plain = inprocess.train_inprocess(
        dataclasses.replace(cfg, critic=CriticConfig(), network=NetworkConfig(hidden=(16,)))
    )
    assert len(metrics) == 2
    for m in metrics[-1]:
        assert m["trpo/kl"] > 0 and np.isfinite(m["critic/loss"])
    for a, b, c in zip(thetas(agents), thetas(again), thetas(plain), strict=True):
        assert torch.isfinite(a).all()
        assert torch.equal(a, b)  # deterministic, the history state reset every iteration
        assert a.numel() > c.numel()  # the policy's input is 3 frames wide
    first = make_learners(cfg)
    assert not torch.equal(thetas(first)[0], thetas(agents)[0])


def test_history_only_for_the_critic_changes_its_fit_not_the_policy_input():
    torch.set_num_threads(1)
    cfg = history_cfg(policy=("none", 4), critic=("stack", 4))
    agents = inprocess.train_inprocess(cfg)
    plain = inprocess.train_inprocess(dataclasses.replace(cfg, critic=CriticConfig()))
    for a, p in zip(agents, plain, strict=True):
        assert a.theta.shape == p.theta.shape
        assert not torch.equal(a.theta, p.theta)  # other advantages, other steps


# ---------------------------------------------------------------- config


def test_history_fields_are_validated_and_survive_the_json_round_trip(tmp_path):
    cfg = history_cfg(policy=("diff", 5), critic=("stack", 6))
    back = RunConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    assert back.network.policy_history == "diff" and back.network.policy_history_frames == 5
    assert back.critic.history == "stack" and back.critic.history_frames == 6
    cfg.save(tmp_path / "config.json")
    assert RunConfig.load(tmp_path / "config.json") == cfg
    assert CriticConfig().history == NetworkConfig().policy_history == "none"
    for bad in (
        lambda: CriticConfig(history="velocity"),
        lambda: CriticConfig(history="stack", history_frames=1),
        lambda: NetworkConfig(policy_history="deltas"),
        lambda: NetworkConfig(policy_history_frames=0),
    ):
        with pytest.raises(ValueError, match="history"):
            bad()


# ---------------------------------------------------------------- a trained team's interface


def test_render_feeds_the_policy_its_history(monkeypatch):
    from agent_node.policy import head_logits
    from matrpo import render

    torch.set_num_threads(1)
    cfg = history_cfg(policy=("diff", 4), iterations=1)
    agents = inprocess.train_inprocess(cfg)
    rng = np.random.default_rng(4)
    stream = [
        [rng.standard_normal((16, d)).astype(np.float32) for d in run_obs_dims(cfg)]
        for _ in range(3)
    ]
    changed = 0
    for t, obs in enumerate(stream):
        got = render.team_actions(cfg, agents, obs, greedy=True, first=np.full(16, t == 0))
        for a in agents:
            before = stream[max(t - 1, 0)][a.q]
            x = np.concatenate([obs[a.q], obs[a.q] - before], axis=1)
            logits = head_logits(a.policy, a.theta, torch.from_numpy(x))[:, a.q]
            np.testing.assert_array_equal(got[:, a.q], logits.argmax(-1).numpy())
            x[:, x.shape[1] // 2 :] = 0  # what acting without the history would give
            stateless = head_logits(a.policy, a.theta, torch.from_numpy(x))[:, a.q].argmax(-1)
            changed += int((stateless.numpy() != got[:, a.q]).sum())
    assert changed > 0  # the history decides some actions, so the comparison is sensitive
    firsts = []
    real = render.team_actions

    def spy(cfg, agents, obs, greedy, first=None):
        firsts.append(bool(first[0]))
        return real(cfg, agents, obs, greedy, first)

    monkeypatch.setattr(render, "team_actions", spy)
    frames, _ = render.play(cfg, agents, render.RenderConfig(episodes=2, steps=4))
    assert len(frames) == 2 * 5
    assert firsts == [True, False, False, False] * 2
