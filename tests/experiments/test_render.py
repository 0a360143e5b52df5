"""matrpo-render: loads a run's checkpoints and writes the trained team acting as a GIF."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from PIL import Image

from agent_node.inprocess import train_inprocess
from agent_node.policy import head_logits
from agent_node.steps import make_learners
from env_server import BatchedEnv
from matrpo.render import RenderConfig, load_team, main, play, team_actions
from run_contract.config import RunConfig

TINY = dict(iterations=2, episodes=2, steps=10, max_cycles=12)


def make_run(tmp_path, mode: str) -> tuple[RunConfig, list]:
    cfg = RunConfig(mode=mode, **TINY)
    cfg = dataclasses.replace(
        cfg,
        update=dataclasses.replace(cfg.update, admm_activations=2),
        network=dataclasses.replace(cfg.network, hidden=(8,)),
    )
    agents = train_inprocess(cfg)
    cfg.save(tmp_path / "config.json")
    for a in agents:
        name = "central" if mode == "centralized" else f"agent_{a.q}"
        a.save_checkpoint(tmp_path / name / "checkpoint.pt")
    return cfg, agents


@pytest.mark.parametrize("mode", ["matrpo", "centralized"])
def test_render_loads_the_trained_parameters_and_writes_every_frame(tmp_path, mode):
    cfg, trained = make_run(tmp_path, mode)
    loaded_cfg, loaded = load_team(tmp_path)
    assert loaded_cfg == cfg
    fresh = make_learners(cfg)
    for a, b, f in zip(trained, loaded, fresh, strict=True):
        assert torch.equal(a.theta, b.theta)
        assert not torch.equal(a.theta, f.theta)  # training moved θ, so loading is observable
    # greedy team actions are each head's argmax of its own agent's trained policy
    obs = [
        np.random.default_rng(1).normal(size=(4, d)).astype(np.float32)
        for d in BatchedEnv(cfg.task, 1, 0, **cfg.env_kwargs()).obs_dims
    ]
    actions = team_actions(cfg, loaded, obs, greedy=True)
    assert actions.shape == (4, cfg.agents)
    for q in range(cfg.agents):
        if mode == "centralized":
            x, learner, head = torch.from_numpy(np.concatenate(obs, 1)), trained[0], q
        else:
            x, learner, head = torch.from_numpy(obs[q]), trained[q], q
        ref = head_logits(learner.policy, learner.theta, x)[:, head].argmax(-1).numpy()
        np.testing.assert_array_equal(actions[:, q], ref)

    out = tmp_path / "team.gif"
    assert main([str(tmp_path), "--out", str(out), "--episodes", "2", "--fps", "20"]) == 0
    with Image.open(out) as gif:
        assert gif.size[0] > 100 and gif.size[1] > 100
        # Pillow merges identical consecutive frames; the total duration still counts them all
        total_ms = 0
        for i in range(gif.n_frames):
            gif.seek(i)
            total_ms += gif.info["duration"]
    assert total_ms == pytest.approx(2 * (cfg.max_cycles + 1) * 50, abs=2 * gif.n_frames)


def test_play_is_reproducible_and_episodes_end_at_the_task_length(tmp_path):
    cfg, _ = make_run(tmp_path, "matrpo")
    _, team = load_team(tmp_path)
    frames, returns = play(cfg, team, RenderConfig(episodes=2, seed=7))
    assert len(frames) == 2 * (cfg.max_cycles + 1) and len(returns) == 2
    frames2, returns2 = play(cfg, team, RenderConfig(episodes=2, seed=7))
    assert returns2 == returns and all(
        np.array_equal(a, b) for a, b in zip(frames, frames2, strict=True)
    )


def test_render_reports_a_missing_checkpoint(tmp_path, caplog):
    make_run(tmp_path, "matrpo")
    (tmp_path / "agent_1" / "checkpoint.pt").unlink()
    assert main([str(tmp_path)]) == 2
    assert "agent_1" in caplog.text
    assert main([str(tmp_path / "nowhere")]) == 2
