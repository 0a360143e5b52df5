"""`matrpo-run --env package.module:factory` over real processes: three PettingZoo families
run 2 iterations each, and the multi-process run equals the in-process one."""

from __future__ import annotations

import json

import pytest
import torch

from agent_node.inprocess import train_inprocess
from run_contract.config import RunConfig

from .cluster import launch, run_to_end

SHORT = ["--iterations", "2", "--episodes", "4", "--admm-activations", "4", "--seed", "2"]
ENVS = {
    # shared reward, N = 3
    "spread": ("mpe2.simple_spread.simple_spread:parallel_env", {"N": 3, "max_cycles": 25}, 25, 3),
    # heterogeneous observation (3, 11) and action (3, 5) sizes
    "speaker_listener": (
        "mpe2.simple_speaker_listener.simple_speaker_listener:parallel_env",
        {"max_cycles": 25},
        25,
        2,
    ),
    # continuous actions: mpe2's navigation with Box(0, 1, (5,)) forces, Gaussian heads
    "spread_continuous": (
        "mpe2.simple_spread.simple_spread:parallel_env",
        {"N": 3, "max_cycles": 25, "continuous_actions": True},
        25,
        3,
    ),
    # SISL, not MPE: image views flattened by the factory (supersuit.flatten_v0)
    "pursuit": (
        "examples.pettingzoo_envs:pursuit",
        {"n_pursuers": 3, "n_evaders": 4, "max_cycles": 20},
        20,
        3,
    ),
}


def run_env(tmp_path, name, *extra):
    spec, kwargs, steps, _ = ENVS[name]
    run_dir = tmp_path / name
    args = ["--env", spec, "--env-kwargs", json.dumps(kwargs), "--steps", str(steps), *SHORT]
    code, out = run_to_end(launch(run_dir, *args, *extra))
    assert code == 0, out
    return run_dir


@pytest.mark.parametrize("name", sorted(ENVS))
def test_an_env_factory_trains_over_the_real_processes(tmp_path, name):
    run_dir = run_env(tmp_path, name)
    n_agents = ENVS[name][3]
    cfg = RunConfig.load(run_dir / "config.json")
    assert cfg.env == ENVS[name][0] and cfg.agents == n_agents
    lines = [json.loads(x) for x in (run_dir / "env_server" / "returns.jsonl").open()]
    assert [x["iteration"] for x in lines] == [0, 1]
    assert all(len(x["agent_returns"]) == n_agents for x in lines)
    for q in range(n_agents):
        metrics = [json.loads(x) for x in (run_dir / f"agent_{q}" / "metrics.jsonl").open()]
        assert len(metrics) == 2 and all(m["trpo/kl"] > 0 for m in metrics)
        assert [m["iteration"] for m in metrics] == [0, 1]
        assert all(type(m["iteration"]) is int for m in metrics)  # as in returns.jsonl
    assert (run_dir / "learning_curve.png").stat().st_size > 0


@pytest.mark.parametrize(
    ("name", "mode"),
    [
        ("speaker_listener", "matrpo"),
        ("speaker_listener", "centralized"),
        ("spread_continuous", "matrpo"),
        ("spread_continuous", "independent"),
    ],
)
def test_an_env_over_processes_equals_the_in_process_run(tmp_path, name, mode):
    """Different observation and action sizes per agent (speaker-listener), and continuous
    actions on Gaussian heads (float actions on the wire), each learner its own process."""
    run_dir = run_env(tmp_path, name, "--mode", mode)
    torch.set_num_threads(1)
    reference = [a.theta for a in train_inprocess(RunConfig.load(run_dir / "config.json"))]
    names = RunConfig.load(run_dir / "config.json").learner_names()
    assert len(names) == len(reference)
    for name, ref in zip(names, reference, strict=True):
        state = torch.load(run_dir / name / "checkpoint.pt", weights_only=True)
        # the parameters; logit_pad is the (fixed) padding of the speaker's 3 of 5 actions
        if name == "speaker_listener":
            assert state["policy"]["logit_pad"].shape == (2, 5)
        params = [t for k, t in state["policy"].items() if k != "logit_pad"]
        theta = torch.cat([t.reshape(-1) for t in params])
        assert state["iteration"] == 2
        assert torch.allclose(theta, ref, atol=1e-5, rtol=0), name
