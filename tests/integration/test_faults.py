"""Faults with nothing lost (issue 7 item 3), with real processes on 127.0.0.1: a killed agent or
env server stops the run with an error naming it, every checkpoint on disk is complete,
``matrpo-run --resume`` ends with the parameters of the uninterrupted run and every iteration's
line exactly once, and a live but silent neighbour fails the run after its timeout instead of
hanging. Plus the file logic of ``run_contract.rundir`` on its own."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import time
from pathlib import Path

import pytest
import torch

from agent_node.agent import Agent
from agent_node.inprocess import train_inprocess
from run_contract import rundir
from run_contract.config import RunConfig
from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig
from tests.procs import wait_until

from .cluster import launch, processes_mentioning, run_to_end, stop

N = 3
TINY = ["--task", "navigation", "--agents", str(N), "--episodes", "4", "--steps", "25",
        "--admm-activations", "4", "--seed", "5", "--grace-s", "5"]  # fmt: skip
LEARNERS = [f"agent_{q}" for q in range(N)]
RUN_S = 180.0
"""bound on every launcher run of these tests (the machine may be shared and slow)."""


# ---------------------------------------------------------------------- helpers


def child_pid(run_dir: Path, name: str, timeout: float = 60.0) -> int:
    """The pid of process `name` from the launcher's log (waits until it is started)."""
    pattern = re.compile(rf"started {name} \(pid (\d+)\)")
    log = run_dir / "logs" / "launcher.log"
    found: list[int] = []

    def started() -> bool:
        text = log.read_text() if log.exists() else ""
        found[:] = [int(m) for m in pattern.findall(text)]
        return bool(found)

    assert wait_until(started, timeout, poll=0.05), f"{name} not started within {timeout} s"
    return found[-1]


def pid_alive(pid: int) -> bool:
    """True if `pid` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def lines(path: Path) -> int:
    return len(path.read_text().splitlines()) if path.exists() else 0


def wait_iterations(run_dir: Path, name: str, n: int, proc, timeout: float = RUN_S) -> None:
    """Wait until learner `name` has completed `n` iterations (bounded; fails if the run ends)."""
    path = run_dir / name / "metrics.jsonl"
    ok = wait_until(lambda: lines(path) >= n or proc.poll() is not None, timeout, poll=0.01)
    assert ok and proc.poll() is None, f"run ended or stalled before {name} did {n} iterations"


def kill_group(pid: int, sig: int = signal.SIGKILL) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, sig)


def iterations_of(path: Path) -> list[int]:
    return [int(json.loads(x)["iteration"]) for x in path.read_text().splitlines()]


def assert_every_checkpoint_complete(
    run_dir: Path, killed_pids: set[int] = frozenset(), names: list[str] = LEARNERS
) -> None:
    """Every checkpoint file loads, holds every part of the state, and its iteration matches
    its name; a temporary file may only be left by a SIGKILLed process."""
    keys = {"iteration", "policy", "critic", "optimizer", "act_gen", "critic_gen", "global_rng"}
    for name in names:
        out = run_dir / name
        for k in rundir.completed(out):
            state = torch.load(rundir.checkpoint_path(out, k), weights_only=True)
            assert keys <= set(state), (name, k, set(state))
            assert state["iteration"] == k, (name, k)
            assert state["optimizer"]["state"], "the critic's Adam moments are saved"
        latest = out / rundir.LATEST
        if latest.exists():  # relinked after each save: the newest or, if killed, the one before
            k = torch.load(latest, weights_only=True)["iteration"]
            assert k in rundir.completed(out)[-2:], (name, k)
        for tmp in out.rglob("*.tmp*"):
            pid = int(tmp.name.rsplit(".tmp", 1)[1])
            assert pid in killed_pids, f"stray temporary {tmp} of a process that was not killed"


def reference(run_dir: Path) -> list[Agent]:
    """The uninterrupted run of the same config (the in-process run, which the multi-process
    run is proven equal to in test_multiprocess)."""
    torch.set_num_threads(1)
    return train_inprocess(RunConfig.load(run_dir / "config.json"))


def assert_same_as(run_dir: Path, expected: dict[str, dict], iterations: int) -> None:
    """Final checkpoints equal `expected` (name -> state dict) and every per-iteration file has
    each iteration exactly once."""
    for name in expected:
        state = torch.load(run_dir / name / rundir.LATEST, weights_only=True)
        assert state["iteration"] == iterations, name
        for part in ("policy", "critic"):
            for key, tensor in expected[name][part].items():
                assert torch.allclose(state[part][key], tensor, atol=1e-6, rtol=0), (name, key)
        assert iterations_of(run_dir / name / "metrics.jsonl") == list(range(iterations)), name
    returns = run_dir / "env_server" / "returns.jsonl"
    assert iterations_of(returns) == list(range(iterations))


def states_of(agents: list[Agent]) -> dict[str, dict]:
    if agents[0].role == "centralized":
        return {"central": agents[0].state_dict()}
    return {f"agent_{a.q}": a.state_dict() for a in agents}


def launcher_message(out: str) -> str:
    found = [line for line in out.splitlines() if "run failed:" in line]
    assert found, out
    return found[-1]


def error_lines(run_dir: Path, name: str) -> list[str]:
    text = (run_dir / "logs" / f"{name}.log").read_text()
    return [x for x in text.splitlines() if " ERROR " in x]


# ---------------------------------------------------------------------- the file logic


def make_learner_dir(out: Path, done: list[int], metrics: int) -> None:
    (out / rundir.CHECKPOINT_DIR).mkdir(parents=True)
    for k in done:
        rundir.checkpoint_path(out, k).write_bytes(b"state %d" % k)
    rows = "".join(json.dumps({"iteration": k}) + "\n" for k in range(metrics))
    (out / "metrics.jsonl").write_text(rows)


def test_resume_point_is_the_last_iteration_every_process_completed(tmp_path):
    # agent_0 got one iteration further than the others before the run stopped
    make_learner_dir(tmp_path / "agent_0", [4, 5], 5)
    make_learner_dir(tmp_path / "agent_1", [3, 4], 4)
    make_learner_dir(tmp_path / "agent_2", [3, 4], 5)  # its line 4 was written, not its ckpt
    returns = tmp_path / "env_server" / "returns.jsonl"
    returns.parent.mkdir()
    returns.write_text("".join(json.dumps({"iteration": k}) + "\n" for k in range(5)))
    assert rundir.resume_point(tmp_path, LEARNERS) == 4
    # the env server's lines bound it too: with 0..2 recorded, 3 is the latest (all have it)
    returns.write_text("".join(json.dumps({"iteration": k}) + "\n" for k in range(3)))
    assert rundir.resume_point(tmp_path, ["agent_1", "agent_2"]) == 3
    returns.write_text('{"iteration": 0}\n{"iteration": 1}\n{"iteration": 2}\n{"iterat')
    assert rundir.resume_point(tmp_path, ["agent_1", "agent_2"]) == 3  # a torn line: not done
    # no iteration every learner has a checkpoint of: from scratch
    assert rundir.resume_point(tmp_path, LEARNERS) == 0
    assert rundir.resume_point(tmp_path, [*LEARNERS, "agent_3"]) == 0


def test_held_run_names_what_a_fresh_start_would_replace(tmp_path):
    assert rundir.held_run(tmp_path / "absent") is None
    (tmp_path / "logs").mkdir()
    (tmp_path / "config.json").write_text("{}")
    assert rundir.held_run(tmp_path) is None  # a config alone (--write-config) is no run
    make_learner_dir(tmp_path / "central", [1, 2], 2)  # e.g. a centralized run before
    make_learner_dir(tmp_path / "agent_0", [], 0)
    assert rundir.held_run(tmp_path) == "checkpoints in central"
    returns = tmp_path / "env_server" / "returns.jsonl"
    returns.parent.mkdir()
    returns.write_text('{"iteration": 0}\n{"iteration": 1}\n{"iterat')
    assert rundir.held_run(tmp_path) == "2 iteration(s) in env_server/returns.jsonl"


def test_preparing_a_learner_dir_drops_later_state_and_temporaries(tmp_path):
    out = tmp_path / "agent_0"
    make_learner_dir(out, [4, 5], 6)
    (out / rundir.CHECKPOINT_DIR / "iteration_000006.pt.tmp123").write_bytes(b"half")
    (out / "metrics.jsonl").write_text((out / "metrics.jsonl").read_text() + '{"iter')
    rundir.prepare_learner_dir(out, 4)
    assert rundir.completed(out) == [4]
    assert not list(out.rglob("*.tmp*"))
    assert iterations_of(out / "metrics.jsonl") == [0, 1, 2, 3]
    assert (out / rundir.LATEST).read_bytes() == b"state 4"
    rundir.prepare_learner_dir(out, 0)  # a fresh start keeps no metrics and no latest link
    assert iterations_of(out / "metrics.jsonl") == [] and not (out / rundir.LATEST).exists()


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    cfg = RunConfig()
    agent = Agent("matrpo", 0, 14, 3, 0, cfg.update, cfg.critic, cfg.network)
    path = tmp_path / "checkpoint.pt"
    agent.save_checkpoint(path)
    before = path.read_bytes()
    agent.iteration = 7
    real_save = torch.save

    def dies_half_way(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        f.truncate(len(before) // 2)  # half the bytes are out when the process "dies"
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        agent.save_checkpoint(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert torch.load(path, weights_only=True)["iteration"] == 0
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_a_checkpoint_restores_every_random_stream_and_the_optimizer(tmp_path):
    """Save after some use, load into a fresh agent through the file: the networks, the
    optimizer, the iteration and every random stream (the agent's own and the global torch,
    numpy and Python ones) continue as they would have."""
    import random

    import numpy as np

    from agent_node.agent import load_checkpoint

    cfg = RunConfig(episodes=2, steps=10, iterations=2, seed=3)
    upd, crit, net = (
        UpdateConfig(admm_activations=2),
        CriticConfig(),
        NetworkConfig(hidden=(8,)),
    )
    cfg = RunConfig(**{**cfg.to_dict(), "update": upd, "critic": crit, "network": net})
    torch.set_num_threads(1)
    first = train_inprocess(cfg)[1]
    path = tmp_path / "checkpoint.pt"
    first.save_checkpoint(path)
    # what the global streams give next, had the process gone on
    expected = (torch.rand(4), np.random.random(4), [random.random() for _ in range(4)])
    torch.manual_seed(11), np.random.seed(12), random.seed(13)  # another process's streams
    fresh = Agent("matrpo", 1, 14, 3, 99, upd, crit, net)  # another seed: nothing shared
    fresh.load_state_dict(load_checkpoint(path))
    assert torch.equal(torch.rand(4), expected[0])
    assert np.array_equal(np.random.random(4), expected[1])
    assert [random.random() for _ in range(4)] == expected[2]
    assert fresh.iteration == first.iteration == 2
    for mine, theirs in ((fresh.policy, first.policy), (fresh.critic, first.critic)):
        a, b = mine.state_dict(), theirs.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    adam, adam_fresh = first.optimizer.state_dict(), fresh.optimizer.state_dict()
    assert adam["state"] and adam["state"].keys() == adam_fresh["state"].keys()
    for k, v in adam["state"].items():
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(v[name], adam_fresh["state"][k][name]), (k, name)
    assert torch.equal(fresh.critic_gen.get_state(), first.critic_gen.get_state())
    obs = np.random.default_rng(0).standard_normal((5, 14)).astype(np.float32)
    assert (fresh.act(obs) == first.act(obs)).all()  # the acting stream too


def test_resume_refuses_what_would_change_the_computation(tmp_path, capsys):
    from matrpo.launcher import main

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--run-dir", str(run_dir), "--resume"])
    assert exc.value.code == 2 and "nothing to resume" in capsys.readouterr().err
    run_dir.mkdir()
    RunConfig(run_id="run", episodes=4).save(run_dir / "config.json")
    with pytest.raises(SystemExit) as exc:
        main(["--run-dir", str(run_dir), "--resume", "--episodes", "5", "--seed", "2"])
    assert exc.value.code == 2
    assert "--resume cannot change episodes, seed" in capsys.readouterr().err


# ---------------------------------------------------------------------- processes


def test_killed_agent_stops_everything_naming_it_and_resume_equals_the_uninterrupted_run(
    tmp_path,
):
    run_dir, iterations = tmp_path / "killed", 6
    proc = launch(run_dir, *TINY, "--iterations", str(iterations))
    try:
        victim = child_pid(run_dir, "agent_1")
        router = child_pid(run_dir, "router")
        wait_iterations(run_dir, "agent_1", 2, proc)
        kill_group(victim)
        started = time.monotonic()
        code, out = run_to_end(proc, timeout=60)
        stopped_s = time.monotonic() - started
    finally:
        stop(proc)
    assert code == 1, out
    message = launcher_message(out)
    assert "agent_1 failed (killed by SIGKILL)" in message, message
    assert "lost agent_1" in message, message  # the others' reasons, as the launcher saw them
    # every survivor stopped on its own, with an error naming the dead agent
    for name in ("env_server", "agent_0", "agent_2"):
        assert any("agent_1" in x for x in error_lines(run_dir, name)), name
        assert f"{name} exit code" in message, (name, message)
    assert stopped_s < 30, stopped_s
    assert processes_mentioning(str(run_dir)) == [] and not pid_alive(router)
    assert_every_checkpoint_complete(run_dir, killed_pids={victim})
    done = iterations_of(run_dir / "env_server" / "returns.jsonl")
    assert 2 <= len(done) < iterations, done  # it really stopped mid-run

    code, out = run_to_end(launch(run_dir, "--resume"), timeout=RUN_S)
    assert code == 0, out
    # agent_1 was killed after its 2nd iteration's metrics line, perhaps before its checkpoint
    start = int(re.search(r"resuming \S+ at iteration (\d+)", out).group(1))
    assert 1 <= start <= len(done), out
    assert_same_as(run_dir, states_of(reference(run_dir)), iterations)
    assert_every_checkpoint_complete(run_dir)
    assert processes_mentioning(str(run_dir)) == []


def test_silent_neighbour_fails_the_run_after_the_link_timeout(tmp_path, monkeypatch):
    here = Path(__file__).parent
    monkeypatch.setenv("MATRPO_AGENT_MODULE", str(here / "silent_agent.py"))
    monkeypatch.setenv("SILENT_AGENT", "1")
    run_dir = tmp_path / "silent"
    proc = launch(run_dir, *TINY, "--iterations", "3", "--link-timeout-s", "3")
    code, out = run_to_end(proc, timeout=RUN_S)
    assert code == 1, out
    message = launcher_message(out)
    # a link timeout names the peer, the timeout and that the peer was alive (silent, not
    # dead). Timeouts cascade: agent 2 may wait on agent 0 (itself waiting on agent 1) and give
    # up first; then agent 0's reason says it had been waiting for agent 1.
    direct = r"no link [^;]* from agent_1 within 3 s \(timeout; agent_1 still alive\)"
    chained = r"\[agent_[02] had waited [\d.]+ s for link [^;]* from agent_1\]"
    assert re.search(r"no link [^;]* within 3 s \(timeout; agent_\d still alive\)", message)
    assert re.search(direct, message) or re.search(chained, message), message
    for name in ("agent_0", "agent_2", "env_server"):
        assert re.search(rf"{name} (failed \()?exit code", message), message  # stopped itself
    assert not (run_dir / "agent_1" / "metrics.jsonl").read_text()  # no iteration completed
    assert processes_mentioning(str(run_dir)) == []


@pytest.mark.slow
def test_killed_env_server_stops_everything_naming_it_and_resume_matches(tmp_path):
    """The env server is SIGKILLed; then one agent is made to lag one checkpoint behind (as if
    it had died before saving), so --resume must restart everybody one iteration earlier than
    the others' newest checkpoints; the result equals an uninterrupted multi-process run."""
    iterations = 6
    whole = tmp_path / "whole"
    code, out = run_to_end(launch(whole, *TINY, "--iterations", str(iterations)), timeout=RUN_S)
    assert code == 0, out
    expected = {n: torch.load(whole / n / rundir.LATEST, weights_only=True) for n in LEARNERS}

    run_dir = tmp_path / "envkill"
    proc = launch(run_dir, *TINY, "--iterations", str(iterations))
    try:
        victim = child_pid(run_dir, "env_server")
        wait_iterations(run_dir, "agent_0", 3, proc)
        kill_group(victim)
        code, out = run_to_end(proc, timeout=60)
    finally:
        stop(proc)
    assert code == 1, out
    message = launcher_message(out)
    assert "env_server failed (killed by SIGKILL)" in message, message
    for name in LEARNERS:
        assert any("lost env_server" in x for x in error_lines(run_dir, name)), name
    assert processes_mentioning(str(run_dir)) == []
    assert_every_checkpoint_complete(run_dir, killed_pids={victim})
    newest = rundir.completed(run_dir / "agent_2")[-1]
    rundir.checkpoint_path(run_dir / "agent_2", newest).unlink()
    assert rundir.resume_point(run_dir, LEARNERS) == newest - 1

    code, out = run_to_end(launch(run_dir, "--resume"), timeout=RUN_S)
    assert code == 0, out
    assert f"at iteration {newest - 1} of {iterations}" in out, out
    assert_same_as(run_dir, expected, iterations)
    assert processes_mentioning(str(run_dir)) == []


@pytest.mark.slow
def test_killed_launcher_takes_its_children_along_and_resume_completes(tmp_path):
    run_dir, iterations = tmp_path / "launcher", 6
    proc = launch(run_dir, *TINY, "--iterations", str(iterations))
    try:
        router = child_pid(run_dir, "router")
        wait_iterations(run_dir, "agent_0", 2, proc)
        os.kill(proc.pid, signal.SIGKILL)  # no clean-up code runs in the launcher
        proc.wait(timeout=10)
        gone = wait_until(
            lambda: not processes_mentioning(str(run_dir)) and not pid_alive(router), 30
        )
    finally:
        for pid in processes_mentioning(str(run_dir)):
            kill_group(pid)
        stop(proc)
    assert gone, "children outlived the launcher"
    assert_every_checkpoint_complete(run_dir)
    code, out = run_to_end(launch(run_dir, "--resume"), timeout=RUN_S)
    assert code == 0, out
    assert_same_as(run_dir, states_of(reference(run_dir)), iterations)


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.0, 0.1, 0.25])
def test_stopped_agent_fails_the_run_within_the_timeouts(tmp_path, delay_s):
    """SIGSTOP freezes an agent with its zenoh threads: depending on where it stops, the env
    server's step timeout, a neighbour's link timeout or the router's lease (the token goes)
    fires first; either way the run ends with an error naming agent_1, and the launcher kills
    the frozen process (SIGTERM stays pending; SIGKILL after --grace-s). Repeated at a few
    points of the run, since where it stops decides which wait notices."""
    run_dir = tmp_path / "stopped"
    args = ["--iterations", "40", "--link-timeout-s", "4", "--step-timeout-s", "4"]
    proc = launch(run_dir, *TINY, *args)
    victim = None
    try:
        victim = child_pid(run_dir, "agent_1")
        wait_iterations(run_dir, "agent_1", 1, proc)
        time.sleep(delay_s)
        kill_group(victim, signal.SIGSTOP)
        started = time.monotonic()
        code, out = run_to_end(proc, timeout=90)
        took = time.monotonic() - started
    finally:
        if victim is not None:
            kill_group(victim, signal.SIGCONT)
            kill_group(victim, signal.SIGKILL)
        stop(proc)
    assert code == 1, out
    message = launcher_message(out)
    # the reason blames agent_1 (the env server's step timeout, a link timeout or its trail,
    # or the lost token), never a process that was merely waiting for it
    blame = r"no action from agent_1|lost agent_1|from agent_1 within 4 s|from agent_1\]"
    assert re.search(blame, message), message
    assert "from env_server within" not in message, message
    assert took < 60, took
    assert processes_mentioning(str(run_dir)) == []


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["independent", "centralized"])
def test_baseline_modes_resume_after_a_killed_learner(tmp_path, mode):
    run_dir, iterations = tmp_path / mode, 5
    name = "central" if mode == "centralized" else "agent_1"
    proc = launch(run_dir, *TINY, "--mode", mode, "--iterations", str(iterations))
    try:
        victim = child_pid(run_dir, name)
        wait_iterations(run_dir, name, 2, proc)
        kill_group(victim)
        code, out = run_to_end(proc, timeout=60)
    finally:
        stop(proc)
    assert code == 1 and f"{name} failed (killed by SIGKILL)" in launcher_message(out), out
    names = [name] if mode == "centralized" else LEARNERS
    assert_every_checkpoint_complete(run_dir, {victim}, names)
    code, out = run_to_end(launch(run_dir, "--resume"), timeout=RUN_S)
    assert code == 0, out
    assert_same_as(run_dir, states_of(reference(run_dir)), iterations)
    assert processes_mentioning(str(run_dir)) == []


@pytest.mark.parametrize("module", ["env_server.server", "agent_node.process"])
def test_a_process_without_its_router_or_config_exits_naming_why(tmp_path, module):
    """The env server and a learner retry the router for start_timeout_s, then exit 1 with one
    error line naming the endpoint (no traceback); a config they cannot load, likewise."""
    import subprocess
    import sys

    from tests.procs import free_port

    RunConfig(start_timeout_s=2.0, iterations=1, episodes=2, steps=4).save(tmp_path / "config.json")
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens
    ids = ["--id", "0"] if module == "agent_node.process" else []

    def run(config: Path) -> tuple[int, str, float]:
        cmd = [sys.executable, "-m", module, "--config", str(config), "--run-dir", str(tmp_path)]
        start = time.monotonic()
        done = subprocess.run(
            [*cmd, "--connect", endpoint, *ids], capture_output=True, text=True, timeout=60
        )
        return done.returncode, done.stdout + done.stderr, time.monotonic() - start

    code, out, took = run(tmp_path / "config.json")
    assert code == 1, out
    assert f"ERROR cannot connect to {endpoint}" in out
    assert "Traceback" not in out
    assert took >= 2.0  # it waited for the router as long as the config says
    (tmp_path / "bad.json").write_text('{"mode": "central"}')
    code, out, _ = run(tmp_path / "bad.json")
    assert code == 1, out
    assert "cannot load config" in out and "mode must be one of" in out
    assert "Traceback" not in out


def test_an_agent_started_late_within_start_timeout_is_waited_for_by_every_peer(tmp_path):
    """Independent TRPO: an agent waits only for the env server's token, and the env server
    for every agent's (start_timeout_s) before it sends step 0. Agents up early must wait for
    step 0 that long too, not blame the env server after step_timeout_s."""
    import subprocess
    import sys

    from tests.procs import free_port

    from .cluster import router

    cfg = RunConfig(run_id="late", mode="independent", iterations=1, episodes=2, steps=5,
                    step_timeout_s=2.0, start_timeout_s=60.0, seed=1)  # fmt: skip
    cfg.save(tmp_path / "config.json")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--config", str(tmp_path / "config.json"), "--run-dir", str(tmp_path)]
    common += ["--connect", endpoint]
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(module: str, name: str, *extra: str) -> subprocess.Popen:
        with open(logs / f"{name}.log", "wb") as out:
            return subprocess.Popen([sys.executable, "-m", module, *common, *extra],
                                    stdout=out, stderr=subprocess.STDOUT)  # fmt: skip

    procs: list[subprocess.Popen] = []
    with router(port):
        try:
            procs.append(start("env_server.server", "env_server"))
            procs += [start("agent_node.process", f"agent_{q}", "--id", str(q)) for q in (0, 1)]
            ready = [logs / f"agent_{q}.log" for q in (0, 1)]
            assert wait_until(lambda: all("ready" in p.read_text() for p in ready), 60)
            time.sleep(3 * cfg.step_timeout_s)  # agent 2 comes up well after step_timeout_s
            procs.append(start("agent_node.process", "agent_2", "--id", "2"))
            assert wait_until(lambda: all(p.poll() is not None for p in procs), 90)
            codes = [p.returncode for p in procs]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait(timeout=10)
    text = {p.name: p.read_text() for p in logs.iterdir()}
    assert codes == [0, 0, 0, 0], text
    assert len((tmp_path / "env_server" / "returns.jsonl").read_text().splitlines()) == 1
    assert processes_mentioning(str(tmp_path)) == []
