"""Helpers for the process tests of the env server and the launcher (127.0.0.1, free ports).

Everything is bounded in time; `tests.procs.leftovers` finds processes left behind without psutil by
scanning /proc for command lines that mention the test's run directory.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from fake_agent import fake_actions

from env_server import BatchedEnv
from run_contract.config import RunConfig
from tests.procs import port_open, wait_until

HERE = Path(__file__).resolve().parent
FAKE_AGENT = HERE / "fake_agent.py"


def small_config(run_dir: Path, **overrides: object) -> tuple[RunConfig, Path]:
    """A small navigation run (N=3, 2 iterations, B=4, T=12) written to run_dir/config.json."""
    fields = dict(
        run_id=run_dir.name.replace("_", "-"),
        iterations=2,
        episodes=4,
        steps=12,
        max_cycles=10,  # T > max_cycles: the auto-reset path is exercised too
        seed=7,
        step_timeout_s=10.0,
        link_timeout_s=1.0,
        start_timeout_s=20.0,
    )
    fields.update(overrides)
    cfg = RunConfig(**fields)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "config.json"
    cfg.save(path)
    return cfg, path


def spawn(args: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``python args...`` with stdout+stderr to ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=dict(os.environ, **(env or {})),
        )


def kill(proc: subprocess.Popen) -> None:
    """Make sure ``proc`` is gone (idempotent)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        proc.wait(timeout=10)


def start_router(port: int, log: Path) -> subprocess.Popen:
    """``python -m bus.router`` on 127.0.0.1:port, waited for (bounded)."""
    proc = spawn(["-m", "bus.router", "--listen", f"tcp/127.0.0.1:{port}"], log)
    if not wait_until(lambda: port_open(port) or proc.poll() is not None, 15):
        kill(proc)
        raise RuntimeError(f"router on {port} did not come up")
    assert proc.poll() is None, log.read_text()
    return proc


def start_server(cfg_path: Path, run_dir: Path, endpoint: str) -> subprocess.Popen:
    args = ["-m", "env_server.server", "--config", str(cfg_path), "--run-dir", str(run_dir)]
    return spawn([*args, "--connect", endpoint], run_dir / "logs" / "env_server.log")


def start_agent(
    cfg_path: Path, run_dir: Path, endpoint: str, q: int, env: dict[str, str] | None = None
) -> subprocess.Popen:
    args = [str(FAKE_AGENT), "--config", str(cfg_path), "--run-dir", str(run_dir)]
    args += ["--connect", endpoint, "--id", str(q)]
    return spawn(args, run_dir / "logs" / f"agent_{q}.log", env)


def read_returns(run_dir: Path) -> list[dict]:
    path = run_dir / "env_server" / "returns.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def recompute(cfg: RunConfig) -> list[dict]:
    """Team and agent returns per iteration, stepping a BatchedEnv in this process with the
    fake agents' actions and a fresh env per iteration (seeded as the protocol says)."""
    out = []
    for k in range(cfg.iterations):
        env = BatchedEnv(cfg.task, cfg.episodes, 0, backend=cfg.env_backend, **cfg.env_kwargs())
        env.reset(seed=cfg.reset_seed(k))
        totals = np.zeros((cfg.episodes, cfg.agents))
        for t in range(cfg.steps):
            joint = np.stack(
                [
                    fake_actions(cfg.seed, q, k, t, cfg.episodes, env.n_actions[q])
                    for q in range(cfg.agents)
                ],
                axis=1,
            )
            totals += env.step(joint).rewards
        out.append({"team_return": totals.sum(axis=1).mean(), "agent_returns": totals.mean(axis=0)})
    return out


def session_members(sids: set[int]) -> list[int]:
    """Live pids whose session id (field 6 of /proc/<pid>/stat) is in ``sids``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[3]) in sids:
            found.append(int(entry.name))
    return found


def interrupt(proc: subprocess.Popen, sig: int = signal.SIGINT) -> None:
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(sig)
