"""matrpo.plots and the launcher's plot inputs: panels follow the data, the reference is cached."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from matrpo.launcher import RANDOM_FILE, learner_metrics, random_reference
from matrpo.plots import plot_learning_curve
from run_contract.config import RunConfig


def png_size(path: Path) -> tuple[int, int]:
    width, height = struct.unpack(">II", path.read_bytes()[16:24])
    return width, height


def returns_file(tmp_path: Path, n: int = 4) -> Path:
    path = tmp_path / "returns.jsonl"
    rows = [
        {"iteration": k, "env_steps": 100 * (k + 1), "team_return": -50.0 + k} for k in range(n)
    ]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_a_panel_per_metric_that_has_data(tmp_path):
    returns = returns_file(tmp_path)
    only_team = plot_learning_curve(returns, tmp_path / "a.png", random_returns=[-60.0] * 4)
    metrics = {
        f"agent_{q}": [
            {"iteration": k, "admm/residual_last": 0.5 / (k + 1), "trpo/kl": 0.002}
            for k in range(4)
        ]
        for q in range(3)
    }
    full = plot_learning_curve(returns, tmp_path / "b.png", metrics=metrics, max_kl=0.003)
    kl_only = {"central": [{"iteration": k, "trpo/kl": 0.01} for k in range(4)]}
    two = plot_learning_curve(returns, tmp_path / "c.png", metrics=kl_only)
    heights = [png_size(p)[1] for p in (only_team, two, full)]
    assert heights[0] < heights[1] < heights[2], heights


def test_the_random_reference_is_computed_once_per_task_size_and_seed(tmp_path, monkeypatch):
    cfg = RunConfig(iterations=3, episodes=4, steps=5, seed=7)
    first = random_reference(cfg, tmp_path)
    assert len(first) == 3 and all(v < 0 for v in first)
    calls = []
    import env_server.random_policy as rp

    real = rp.random_team_returns
    monkeypatch.setattr(rp, "random_team_returns", lambda c: calls.append(c) or real(c))
    assert random_reference(cfg, tmp_path) == first and not calls  # read back, not recomputed
    other = RunConfig(iterations=3, episodes=4, steps=5, seed=8)
    assert random_reference(other, tmp_path) != first and len(calls) == 1
    (tmp_path / RANDOM_FILE).write_text("{not json")
    assert random_reference(other, tmp_path) == random_reference(other, tmp_path / "fresh")


def test_the_random_reference_of_one_env_factory_is_not_taken_for_another(tmp_path, monkeypatch):
    from env_server import with_env_spaces

    def cfg(factory: str) -> RunConfig:
        return with_env_spaces(
            RunConfig(
                env=factory, env_options={"max_cycles": 5}, iterations=2, episodes=2, steps=5
            )  # fmt: skip
        )

    # mpe2's unversioned modules, which every release in pyproject.toml's range has
    spread = cfg("mpe2.simple_spread.simple_spread:parallel_env")
    speaker = cfg("mpe2.simple_speaker_listener.simple_speaker_listener:parallel_env")
    assert spread.env_kwargs() == speaker.env_kwargs()  # the same keyword arguments
    random_reference(spread, tmp_path)
    calls = []
    import env_server.random_policy as rp

    real = rp.random_team_returns
    monkeypatch.setattr(rp, "random_team_returns", lambda c: calls.append(c) or real(c))
    assert random_reference(speaker, tmp_path) == random_reference(speaker, tmp_path / "own")
    assert len(calls) == 2  # computed for speaker_listener, not read from spread's file


@pytest.mark.parametrize("present", [[0, 2], []])
def test_learner_metrics_reads_what_this_host_has(tmp_path, present):
    cfg = RunConfig(n_agents=3)
    for q in present:
        (tmp_path / f"agent_{q}").mkdir()
        (tmp_path / f"agent_{q}" / "metrics.jsonl").write_text('{"iteration": 0, "trpo/kl": 1}\n')
    got = learner_metrics(cfg, tmp_path)
    assert sorted(got) == [f"agent_{q}" for q in present]
    assert all(rows == [{"iteration": 0, "trpo/kl": 1}] for rows in got.values())
