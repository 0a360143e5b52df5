"""results/fig2/commit.sh in a scratch git repository: what it stages, and what only --stop
stages (the unfinished runs' checkpoints)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def git(repo: Path, *args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=repo, check=True, capture_output=True, text=True
    ).stdout


def scratch_repo(tmp_path: Path) -> tuple[Path, Path]:
    """A repository holding the fig2 scripts and one sweep: run a finished since the last
    commit (its folder was committed while it ran), run b unfinished (folder on disk)."""
    repo = tmp_path / "repo"
    fig2 = repo / "results" / "fig2"
    fig2.mkdir(parents=True)
    for name in ("commit.sh", "fig2.py", "behaviour.py", "dynamics.py"):
        shutil.copy(ROOT / "results" / "fig2" / name, fig2 / name)
    (repo / ".venv").symlink_to(Path(ROOT / ".venv").resolve())
    (repo / ".gitignore").write_text(".venv\nruns/\n")
    sweep = fig2 / "nav3" / "matrpo"
    runs = [
        {"name": name, "method": "matrpo", "seed": seed, "iterations": 2, "status": status}
        for name, seed, status in (("matrpo_seed0", 0, "pending"), ("matrpo_seed1", 1, "pending"))
    ]
    for run in runs:
        folder = sweep / "runs" / run["name"] / "agent_0" / "checkpoints"
        folder.mkdir(parents=True)
        (folder / "iteration_000001.pt").write_bytes(b"state")
    sweep.mkdir(parents=True, exist_ok=True)
    (sweep / "manifest.json").write_text(json.dumps({"machine": "m", "runs": runs}))
    (sweep / "commands.txt").write_text("matrpo-experiment ...\n")
    git(repo, "init", "-q")
    git(repo, "config", "user.email", "t@example.com")
    git(repo, "config", "user.name", "t")
    git(repo, "add", ".gitignore", "results")
    git(repo, "add", "-f", str(sweep / "runs" / "matrpo_seed0"))
    git(repo, "commit", "-q", "-m", "the last session's end: run 0 unfinished")
    # since then run 0 finished (its rows in returns.csv) and run 1 started
    runs[0]["status"] = "done"
    (sweep / "manifest.json").write_text(json.dumps({"machine": "m", "runs": runs}))
    (sweep / "returns.csv").write_text(
        "method,task,n_agents,seed,iteration,env_steps,team_return,wall_s\n"
        "matrpo,navigation,3,0,0,100,-200.0,1.0\nmatrpo,navigation,3,0,1,200,-190.0,2.0\n"
    )
    return repo, sweep


def commit_sh(repo: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "results/fig2/commit.sh", *args],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_commit_keeps_results_and_drops_finished_runs_folders(tmp_path):
    repo, sweep = scratch_repo(tmp_path)
    done = commit_sh(repo, "results so far")
    assert done.returncode == 0, done.stderr
    files = set(git(repo, "ls-files").split())
    rel = sweep.relative_to(repo)
    assert {f"{rel}/returns.csv", f"{rel}/manifest.json", "results/fig2/tables.md"} <= files
    assert {
        "results/fig2/fig2.png",
        "results/fig2/behaviour.md",
        "results/fig2/dynamics.md",
    } <= files
    assert not any(f.startswith(f"{rel}/runs/matrpo_seed0/") for f in files)  # finished
    assert not any(f.startswith(f"{rel}/runs/matrpo_seed1/") for f in files)  # only with --stop
    assert git(repo, "log", "-1", "--format=%s").strip() == "results so far"
    assert (sweep / "runs" / "matrpo_seed0").is_dir()  # taken out of the index, not deleted


def stand_in(cwd: Path) -> subprocess.Popen:
    """A process that looks like run.sh to pgrep (its own process group, as run.sh's)."""
    return subprocess.Popen(
        ["bash", "-c", 'exec -a "bash results/fig2/run.sh" sleep 120'],
        cwd=cwd,
        start_new_session=True,
    )


def test_commit_with_stop_ends_this_checkouts_sweeps_and_keeps_the_unfinished_runs(tmp_path):
    repo, sweep = scratch_repo(tmp_path)
    (tmp_path / "other").mkdir()
    # as the real run.sh: its lanes are subshells, so several processes of one group match,
    # and the group is gone before the later ones are looked at
    (repo / "results" / "fig2" / "run.sh").write_text("(sleep 120) & (sleep 120) & wait\n")
    mine = subprocess.Popen(["bash", "results/fig2/run.sh"], cwd=repo, start_new_session=True)
    other = stand_in(tmp_path / "other")
    try:
        time.sleep(0.2)
        done = commit_sh(repo, "--stop", "end of session")
        assert done.returncode == 0, done.stderr
        assert mine.wait(timeout=10) == -signal.SIGTERM  # this checkout's: stopped
        assert other.poll() is None  # another checkout's sweeps are not this one's to stop
    finally:
        for proc in (mine, other):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    files = set(git(repo, "ls-files").split())
    rel = sweep.relative_to(repo)
    assert f"{rel}/runs/matrpo_seed1/agent_0/checkpoints/iteration_000001.pt" in files
    assert not any(f.startswith(f"{rel}/runs/matrpo_seed0/") for f in files)
    again = commit_sh(repo, "nothing new")
    assert again.returncode == 0 and "nothing new to commit" in again.stdout
