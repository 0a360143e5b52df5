"""--tensorboard over the real processes: each process's own scalars under <run-dir>/<process>/tb/,
private folders, the team's return only at the env server, and a resume that draws no step twice."""

from __future__ import annotations

import json
import stat

import pytest

from .cluster import launch, processes_mentioning, run_to_end

event_accumulator = pytest.importorskip(
    "tensorboard.backend.event_processing.event_accumulator", reason="the tensorboard extra"
)
TINY = ["--episodes", "3", "--steps", "10", "--seed", "2", "--admm-activations", "4"]


def scalars(folder) -> dict[str, list[tuple[int, float]]]:
    acc = event_accumulator.EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(s.step, s.value) for s in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_each_process_writes_its_own_scalars_and_a_resume_purges_redone_steps(tmp_path):
    run_dir = tmp_path / "tb-run"
    code, out = run_to_end(launch(run_dir, "--iterations", "2", *TINY, "--tensorboard"))
    assert code == 0, out
    names = ["agent_0", "agent_1", "agent_2", "env_server"]
    assert sorted(p.parent.name for p in run_dir.glob("*/tb")) == names
    for name in names:
        assert stat.S_IMODE((run_dir / name / "tb").stat().st_mode) == 0o700, name
    env = scalars(run_dir / "env_server" / "tb")
    assert sorted(env) == ["env/drops", "rollout/team_return"]  # no agent's own return
    returns = [json.loads(x) for x in (run_dir / "env_server" / "returns.jsonl").open()]
    assert [s for s, _ in env["rollout/team_return"]] == [0, 1]
    for (_, value), line in zip(env["rollout/team_return"], returns, strict=True):
        assert value == pytest.approx(line["team_return"], rel=1e-6)
    metrics = [json.loads(x) for x in (run_dir / "agent_1" / "metrics.jsonl").open()]
    agent = scalars(run_dir / "agent_1" / "tb")
    for name in ("admm/residual_last", "trpo/kl", "rollout/own_return", "time/update_s"):
        assert [v for _, v in agent[name]] == pytest.approx([m[name] for m in metrics], rel=1e-6)
    # resume to 3 iterations: iteration 2 is new, 0 and 1 are not drawn twice
    code, out = run_to_end(launch(run_dir, "--resume", "--iterations", "3"))
    assert code == 0, out
    # --no-tensorboard on a further resume: no new scalars
    code, out = run_to_end(launch(run_dir, "--resume", "--iterations", "4", "--no-tensorboard"))
    assert code == 0, out
    agent = scalars(run_dir / "agent_1" / "tb")
    assert [s for s, _ in agent["trpo/kl"]] == [0, 1, 2]
    env = scalars(run_dir / "env_server" / "tb")["rollout/team_return"]
    assert [s for s, _ in env] == [0, 1, 2]
    assert processes_mentioning(str(run_dir)) == []


def test_tensorboard_without_the_package_is_a_clear_error(tmp_path, monkeypatch, capsys):
    from matrpo import launcher
    from run_contract import tensorboard

    monkeypatch.setattr(tensorboard.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(SystemExit) as exc:
        launcher.main(["--run-dir", str(tmp_path / "r"), "--tensorboard"])
    assert exc.value.code == 2
    assert tensorboard.MISSING in capsys.readouterr().err


def test_a_writer_that_starts_again_at_step_k_hides_the_earlier_attempt_from_k_on(tmp_path):
    from run_contract.tensorboard import ScalarWriter

    first = ScalarWriter(tmp_path, "agent_0")
    for k in range(4):
        first.write(k, {"trpo/kl": float(k), "iteration": float(k), "flag": True})
    first.close()
    again = ScalarWriter(tmp_path, "agent_0", first_step=2)
    for k in (2, 3):
        again.write(k, {"trpo/kl": 10.0 + k, "bad": float("nan")})
    again.close()
    got = scalars(tmp_path / "agent_0" / "tb")
    assert sorted(got) == ["trpo/kl"]  # no iteration, bool or non-finite scalars
    assert got["trpo/kl"] == [(0, 0.0), (1, 1.0), (2, 12.0), (3, 13.0)]
    # a fresh start over it (matrpo-run --overwrite) draws only its own steps
    fresh = ScalarWriter(tmp_path, "agent_0")
    fresh.write(0, {"trpo/kl": 7.0})
    fresh.close()
    assert scalars(tmp_path / "agent_0" / "tb") == {"trpo/kl": [(0, 7.0)]}
