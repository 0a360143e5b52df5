"""Checkpoints are data, not code, and each process's files are its own (security issue item 1),
with real processes and real files: a planted pickle checkpoint runs nothing on ``--resume``
nor in ``matrpo-render`` (both fail naming the file), and after a short real run every folder a
process writes is 0700 and every file in it 0600, also where an earlier run left wider modes."""

from __future__ import annotations

import os
import pickle
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from run_contract import rundir
from run_contract.config import RunConfig
from tests.procs import free_port

from .cluster import launch, processes_mentioning, run_to_end

PY = sys.executable
BOUND_S = 120.0
"""bound on every process these tests start."""


class Planted:
    """Unpickling this runs ``exec`` of its code: what an attacker's checkpoint would do."""

    def __init__(self, code: str) -> None:
        self.code = code

    def __reduce__(self):
        return (exec, (self.code,))


def plant(path: Path, marker: Path, how: str) -> None:
    """A checkpoint at ``path`` whose loading with ``weights_only=False`` creates ``marker``:
    a plain pickle, or the same object in torch's own (zip) format."""
    payload = {"iteration": 1, "policy": Planted(f"open({str(marker)!r}, 'w').write('ran')")}
    path.parent.mkdir(parents=True, exist_ok=True)
    if how == "pickle":
        path.write_bytes(pickle.dumps(payload, protocol=2))
    else:
        torch.save(payload, path)


def small_run_dir(tmp_path: Path) -> Path:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    RunConfig(run_id="planted", n_agents=3, episodes=2, steps=5, iterations=2).save(
        run_dir / "config.json"
    )
    return run_dir


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=BOUND_S)


@pytest.mark.parametrize("how", ["pickle", "torch.save"])
def test_the_planted_pickle_really_runs_code_without_weights_only(tmp_path, how):
    """The control: the planted file is an attack, loaded the old way (in a child process; a
    plain pickle runs its code as torch reads it for a magic number, then fails)."""
    marker = tmp_path / "marker"
    path = tmp_path / "iteration_000001.pt"
    plant(path, marker, how)
    code = f"import torch; torch.load({str(path)!r}, weights_only=False)"
    done = run([PY, "-c", code])
    assert marker.read_text() == "ran", done.stderr


@pytest.mark.parametrize("resume", [["--resume-from", "1"], ["--resume"]])
@pytest.mark.parametrize("how", ["pickle", "torch.save"])
def test_a_planted_checkpoint_runs_nothing_on_resume(tmp_path, how, resume):
    """``matrpo-agent --resume-from 1`` (and ``--resume``, the newest checkpoint) on a planted
    ``agent_0/checkpoints/iteration_000001.pt``: exit 1, an error naming the file, no marker,
    nothing of the folder changed, and no session opened (the router endpoint is dead)."""
    run_dir, marker = small_run_dir(tmp_path), tmp_path / "marker"
    planted = rundir.checkpoint_path(run_dir / "agent_0", 1)
    plant(planted, marker, how)
    before = planted.read_bytes()
    config, dead = str(run_dir / "config.json"), f"tcp/127.0.0.1:{free_port()}"
    cmd = [PY, "-m", "agent_node.process", "--id", "0", "--config", config,
           "--run-dir", str(run_dir), "--connect", dead, *resume]  # fmt: skip
    done = run(cmd)
    assert done.returncode == 1, done.stderr
    assert not marker.exists(), "the planted checkpoint ran code"
    assert f"refusing checkpoint {planted}" in done.stderr, done.stderr
    assert "weights_only=True" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr, done.stderr  # a clear error, not a crash
    assert planted.read_bytes() == before


@pytest.mark.parametrize("how", ["pickle", "torch.save"])
def test_a_planted_checkpoint_runs_nothing_in_render(tmp_path, how):
    """``matrpo-render`` reads ``agent_0/checkpoint.pt``, the hard link to the newest
    checkpoint, as a run leaves it: exit 2, the file named, no marker, no GIF."""
    run_dir, marker = small_run_dir(tmp_path), tmp_path / "marker"
    planted = rundir.checkpoint_path(run_dir / "agent_0", 1)
    plant(planted, marker, how)
    rundir.link_latest(planted, run_dir / "agent_0" / rundir.LATEST)
    gif = tmp_path / "team.gif"
    done = run([PY, "-m", "matrpo.render", str(run_dir), "--out", str(gif), "--steps", "2"])
    assert done.returncode == 2, done.stderr
    assert not marker.exists(), "the planted checkpoint ran code"
    assert f"refusing checkpoint {run_dir / 'agent_0' / rundir.LATEST}" in done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    assert not gif.exists()


def test_a_real_checkpoint_loads_with_weights_only(tmp_path):
    """What an agent saves is data only: ``torch.load(weights_only=True)`` takes it whole, and
    its numpy RNG state is tensors and numbers, no ndarray."""
    from agent_node.agent import load_checkpoint
    from agent_node.steps import make_learners

    agent = make_learners(RunConfig(n_agents=3))[1]
    path = tmp_path / "agent_1" / "checkpoint.pt"
    agent.save_checkpoint(path)
    state = load_checkpoint(path)
    assert isinstance(state["global_rng"]["numpy"]["key"], torch.Tensor)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700


def modes(folder: Path) -> dict[str, int]:
    """{path relative to folder: permission bits} of everything under it, folder included."""
    out = {".": stat.S_IMODE(folder.stat().st_mode)}
    for p in folder.rglob("*"):
        out[str(p.relative_to(folder))] = stat.S_IMODE(p.lstat().st_mode)
    return out


def test_a_short_real_run_leaves_private_folders_and_files(tmp_path):
    """A 2-iteration run of the launcher (router, env server, 3 agents), in a run directory an
    earlier run left with 0755 folders and a 0644 file: every process's folder, its
    checkpoints/ and logs/ are 0700, every file in them 0600; config.json stays readable."""
    run_dir = tmp_path / "run"
    for name in ("agent_0", "env_server", "logs"):
        (run_dir / name).mkdir(parents=True)
        os.chmod(run_dir / name, 0o755)
    stale = run_dir / "agent_0" / "notes.txt"
    stale.write_text("left by an earlier run")
    os.chmod(stale, 0o644)
    args = ["--task", "navigation", "--agents", "3", "--iterations", "2", "--episodes", "2",
            "--steps", "10", "--admm-activations", "2", "--seed", "1"]  # fmt: skip
    code, out = run_to_end(launch(run_dir, *args), timeout=BOUND_S * 2)
    assert code == 0, out
    assert processes_mentioning(str(run_dir)) == []
    for name in ("agent_0", "agent_1", "agent_2", "env_server", "logs"):
        found = modes(run_dir / name)
        dirs = {p: m for p, m in found.items() if (run_dir / name / p).is_dir()}
        files = {p: m for p, m in found.items() if p not in dirs}
        assert set(dirs.values()) == {0o700}, (name, dirs)
        assert files and set(files.values()) == {0o600}, (name, files)
    assert {"checkpoints", "metrics.jsonl", "checkpoint.pt"} <= set(modes(run_dir / "agent_1"))
    assert "returns.jsonl" in modes(run_dir / "env_server")
    assert {"launcher.log", "router.log", "agent_2.log"} <= set(modes(run_dir / "logs"))
    assert stat.S_IMODE(stale.stat().st_mode) == 0o600
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE((run_dir / "config.json").stat().st_mode) == 0o644 & ~umask
