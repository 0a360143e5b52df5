"""The matrpo-run launcher with real processes on 127.0.0.1 (fake agents via MATRPO_AGENT_MODULE).

Every run is bounded (launcher --timeout-s and subprocess timeouts); after each one no process
whose command line mentions the run directory may be alive and the router port must be closed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from launcher_procs import FAKE_AGENT, session_members

from matrpo import launcher
from run_contract.config import RunConfig
from tests.procs import free_port, leftovers, port_open, wait_until

FLAGS = [
    "--task", "--agents", "--hunters", "--banks", "--iterations", "--episodes", "--steps",
    "--seed", "--run-dir", "--mode", "--schedule", "--topology", "--admm-activations", "--beta",
    "--max-kl", "--cg-recycle", "--rollout-chunks", "--env-backend", "--listen", "--connect",
    "--run-id", "--config", "--set", "--resume", "--overwrite",
    "--log-level",
    "--no-progress", "--timeout-s", "--grace-s",
]  # fmt: skip
SMALL = ["--iterations", "2", "--episodes", "3", "--steps", "8", "--seed", "3"]


def _launch(run_dir: Path, *extra: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "matrpo.launcher", "--run-dir", str(run_dir), *SMALL]
    cmd += ["--timeout-s", "60", "--grace-s", "5", *extra]
    full_env = {**os.environ, launcher.AGENT_MODULE_ENV: str(FAKE_AGENT)}
    full_env.update(env or {})
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=full_env
    )


def _finish(proc: subprocess.Popen, timeout: float = 60) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    return proc.returncode, out, err


def _child_pids(run_dir: Path) -> set[int]:
    """Pids of the processes the launcher started (each leads its own session)."""
    text = (run_dir / "logs" / "launcher.log").read_text()
    return {int(m) for m in re.findall(r"started \S+ \(pid (\d+)\)", text)}


def _assert_nothing_left(run_dir: Path, port: int | None = None) -> None:
    assert wait_until(lambda: leftovers(str(run_dir)) == [], 5), leftovers(str(run_dir))
    sids = _child_pids(run_dir)
    assert sids, "the launcher logged no child"
    assert session_members(sids) == [], "a process of a child's session is still alive"
    if port is not None:
        assert wait_until(lambda: not port_open(port), 5), f"port {port} still listening"


# ---------------------------------------------------------------------- in-process


def test_help_documents_every_flag(capsys):
    with pytest.raises(SystemExit) as exc:
        launcher.main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for flag in FLAGS:
        assert flag in text, flag
    actions = launcher.build_parser()._actions
    assert all(a.help for a in actions), [a.dest for a in actions if not a.help]


def test_config_file_then_flags(tmp_path):
    base = RunConfig(iterations=5, episodes=9, seed=4, mode="independent")
    base.save(tmp_path / "base.json")
    args = launcher.build_parser().parse_args(
        ["--run-dir", str(tmp_path / "my run:#1"), "--config", str(tmp_path / "base.json"),
         "--iterations", "2", "--beta", "5", "--max-kl", "0.001", "--admm-activations", "7",
         "--task", "treasure", "--hunters", "2", "--banks", "1", "--cg-recycle", "13",
         "--rollout-chunks", "3"]
    )  # fmt: skip
    cfg = launcher.build_config(args)
    assert (cfg.iterations, cfg.episodes, cfg.seed, cfg.mode) == (2, 9, 4, "independent")
    assert (cfg.update.beta, cfg.update.max_kl, cfg.update.admm_activations) == (5.0, 0.001, 7)
    assert cfg.update.cg_recycle == 13 and cfg.rollout_chunks == 3
    assert (cfg.task, cfg.agents) == ("treasure", 3)
    assert cfg.run_id == "my-run-1"
    args = launcher.build_parser().parse_args(["--run-dir", str(tmp_path), "--run-id", "x.y"])
    assert launcher.build_config(args).run_id == "x.y"


def test_a_fresh_run_takes_table_i_for_its_task_and_flags_win(tmp_path):
    """Without --config, δ/N, K and β are Table I's for the task and N (treasure 6 + 2 is the
    paper's N = 8), RunConfig's where Table I does not list it; flags override both."""

    def config(*flags: str) -> RunConfig:
        args = launcher.build_parser().parse_args(["--run-dir", str(tmp_path), *flags])
        return launcher.build_config(args)

    def update(cfg: RunConfig) -> tuple:
        return (cfg.update.max_kl, cfg.update.admm_activations, cfg.update.beta)

    assert update(config("--task", "treasure")) == (0.001, 200, 5.0)
    assert update(config("--agents", "6")) == (0.003, 150, 1.0)
    d = RunConfig().update
    assert update(config("--agents", "4")) == (d.max_kl, d.admm_activations, d.beta)
    assert update(config("--task", "treasure", "--beta", "2")) == (0.001, 200, 2.0)
    RunConfig(task="treasure").save(tmp_path / "base.json")  # a config file is taken as it is
    assert update(config("--config", str(tmp_path / "base.json"))) == update(RunConfig())


def test_set_overrides_any_field_after_table_i_and_flags(tmp_path, capsys):
    args = launcher.build_parser().parse_args(
        ["--run-dir", str(tmp_path), "--beta", "2", "--set", "update.beta=7",
         "--set", "update.other_heads=copies", "--set", "update.guard=false",
         "--set", "schedule=jacobi", "--set", "critic.history=diff"]
    )  # fmt: skip
    cfg = launcher.build_config(args)
    assert cfg.update.beta == 7.0 and cfg.update.other_heads == "copies"
    assert cfg.update.guard is False and cfg.schedule == "jacobi"
    assert cfg.critic.history == "diff" and cfg.update.admm_activations == 100  # Table I
    for bad, says in (("update.nope=1", "nope"), ("update.beta=x", "update.beta"),
                      ("update.guard=true", "guard")):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            launcher.main(["--run-dir", str(tmp_path), "--set", bad])
        assert exc.value.code == 2
        assert says in capsys.readouterr().err, bad


def test_bad_flags_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        launcher.main(["--run-dir", str(tmp_path), "--iterations", "0"])
    assert exc.value.code == 2
    assert "iterations" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        launcher.main(["--run-dir", str(tmp_path), "--episodes", "10", "--rollout-chunks", "4"])
    assert exc.value.code == 2
    assert "multiple of rollout_chunks" in capsys.readouterr().err


# ---------------------------------------------------------------------- processes


def test_run_completes_and_leaves_the_run_directory(tmp_path):
    run_dir = tmp_path / "demo run"
    port = free_port()
    code, out, err = _finish(_launch(run_dir, "--listen", f"tcp/127.0.0.1:{port}"))
    assert code == 0, err
    assert "matrpo/demo-run/" in out
    assert f"tcp/127.0.0.1:{port}" in out
    cfg = RunConfig.load(run_dir / "config.json")
    assert (cfg.run_id, cfg.iterations, cfg.episodes, cfg.steps) == ("demo-run", 2, 3, 8)
    rows = [
        json.loads(x) for x in (run_dir / "env_server" / "returns.jsonl").read_text().splitlines()
    ]
    assert [r["env_steps"] for r in rows] == [24, 48]
    assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the plot's random reference: computed once for this task, size and seed, and stored
    from env_server.random_policy import random_team_returns

    stored = json.loads((run_dir / "random_returns.json").read_text())
    assert stored["team_return"] == [team for team, _ in random_team_returns(cfg)]
    assert len(stored["team_return"]) == 2
    for name in ("router", "env_server", "agent_0", "agent_1", "agent_2"):
        assert (run_dir / "logs" / f"{name}.log").exists(), name
    assert "iterations" in err  # the progress bar
    # a clean terminal: the bar and the lines that matter; the INFO lines are in the log file
    terminal = out + err
    assert " INFO " not in terminal and "started agent_0" not in terminal, terminal
    assert "started agent_0" in (run_dir / "logs" / "launcher.log").read_text()
    assert f"done: 2 iterations, last team return {rows[-1]['team_return']:.4f}" in out
    assert str(run_dir / "learning_curve.png") in out
    _assert_nothing_left(run_dir, port)


def test_a_run_directory_that_holds_a_run_is_refused_unless_resumed_or_overwritten(tmp_path):
    run_dir = tmp_path / "run"
    code, _, err = _finish(_launch(run_dir, "--run-id", "custom"))
    assert code == 0, err
    returns = run_dir / "env_server" / "returns.jsonl"
    kept = returns.read_bytes()
    code, _, err = _finish(_launch(run_dir))  # a fresh start would replace the returns
    assert code == 2
    assert "holds a run (2 iteration(s) in env_server/returns.jsonl)" in err
    assert "--resume continues it, --overwrite starts it again" in err
    assert returns.read_bytes() == kept
    code, _, err = _finish(_launch(run_dir, "--resume", "--overwrite"))
    assert code == 2 and "not both" in err
    # the resumed run keeps the key space it was started with, not the directory's name
    code, out, err = _finish(_launch(run_dir, "--resume", "--no-progress"))
    assert code == 0, err
    assert "matrpo/custom/" in out
    assert RunConfig.load(run_dir / "config.json").run_id == "custom"
    code, out, err = _finish(_launch(run_dir, "--overwrite", "--no-progress"))
    assert code == 0, err
    assert RunConfig.load(run_dir / "config.json").run_id == "run"
    assert len(returns.read_text().splitlines()) == 2
    _assert_nothing_left(run_dir)


def test_write_config_does_not_replace_the_config_of_a_run_it_holds(tmp_path, capsys):
    run_dir = tmp_path / "run"
    (run_dir / "env_server").mkdir(parents=True)
    (run_dir / "env_server" / "returns.jsonl").write_text('{"iteration": 0}\n')
    with pytest.raises(SystemExit) as exc:
        launcher.main(["--run-dir", str(run_dir), "--write-config", "--beta", "5"])
    assert exc.value.code == 2 and "holds a run" in capsys.readouterr().err
    assert not (run_dir / "config.json").exists()
    # a config written elsewhere (compose's public/config.json) replaces nothing of the run
    other = run_dir / "public" / "config.json"
    assert launcher.main(["--run-dir", str(run_dir), "--write-config", str(other)]) == 0
    assert RunConfig.load(other).run_id == "run" and not (run_dir / "config.json").exists()
    # a run directory it cannot read is an error that says so, not a traceback
    (run_dir / "env_server" / "returns.jsonl").unlink()
    (run_dir / "env_server" / "returns.jsonl").mkdir()
    with pytest.raises(SystemExit) as exc:
        launcher.main(["--run-dir", str(run_dir)])
    assert exc.value.code == 2 and "cannot tell what it holds" in capsys.readouterr().err


def test_verbose_prints_the_launcher_log_on_the_terminal(tmp_path):
    run_dir = tmp_path / "run"
    code, out, err = _finish(_launch(run_dir, "--no-progress", "--verbose"))
    assert code == 0, err
    assert "matrpo.launcher INFO started agent_0" in err
    assert "done: 2 iterations" in out
    _assert_nothing_left(run_dir)


def test_killed_agent_fails_the_run_naming_it(tmp_path):
    run_dir = tmp_path / "run"
    port = free_port()
    proc = _launch(
        run_dir, "--listen", f"tcp/127.0.0.1:{port}", "--no-progress",
        env={"FAKE_AGENT_DIE": "2:0:4"},
    )  # fmt: skip
    code, out, err = _finish(proc)
    assert code == 1, err
    assert "agent_2 failed (killed by SIGKILL)" in err
    assert str(run_dir / "logs" / "agent_2.log") in err
    assert not (run_dir / "learning_curve.png").exists()
    _assert_nothing_left(run_dir, port)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_stops_every_process(tmp_path, sig):
    run_dir = tmp_path / "run"
    port = free_port()
    proc = _launch(
        run_dir, "--listen", f"tcp/127.0.0.1:{port}", "--no-progress",
        env={"FAKE_AGENT_DELAY_S": "0.5"},  # slow enough to be mid-run
    )  # fmt: skip
    try:
        agent_log = run_dir / "logs" / "agent_0.log"
        assert wait_until(lambda: agent_log.exists() and len(leftovers(str(run_dir))) >= 5, 20)
        time.sleep(1.0)
        t0 = time.monotonic()
        proc.send_signal(sig)
        code, out, err = _finish(proc, timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 128 + sig, err
    assert time.monotonic() - t0 < 10
    assert "interrupted" in err
    assert not (run_dir / "learning_curve.png").exists()  # it was stopped mid-run
    _assert_nothing_left(run_dir, port)


def test_busy_router_port_fails_naming_the_router(tmp_path):
    run_dir = tmp_path / "run"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code, out, err = _finish(
            _launch(run_dir, "--listen", f"tcp/127.0.0.1:{port}", "--no-progress"), timeout=30
        )
    assert code == 1, err
    assert "router failed" in err
    assert str(run_dir / "logs" / "router.log") in err
    _assert_nothing_left(run_dir)


# ---------------------------------------------------------------------- authentication


def _passwords(path: Path) -> list[str]:
    return [line.split(":", 1)[1] for line in path.read_text().splitlines()]


@pytest.mark.parametrize("no_auth", [False, True], ids=["default", "no-auth"])
def test_embedded_router_authenticates_every_process(tmp_path, no_auth):
    run_dir = tmp_path / "run"
    port = free_port()
    extra = ["--listen", f"tcp/127.0.0.1:{port}", "--no-progress"]
    code, out, err = _finish(_launch(run_dir, *extra, *(["--no-auth"] if no_auth else [])))
    assert code == 0, err
    router_log = (run_dir / "logs" / "router.log").read_text()
    creds = run_dir / "credentials"
    if no_auth:
        assert "access control" not in router_log and not creds.exists()
        _assert_nothing_left(run_dir, port)
        return
    assert "access control on (default deny" in router_log
    assert "authentication on" in router_log
    assert "(authenticated, access control)" in out
    assert oct(creds.stat().st_mode & 0o777) == "0o700"
    users = ["env_server", "agent_0", "agent_1", "agent_2"]
    for user in users:
        assert oct((creds / f"{user}.json").stat().st_mode & 0o777) == "0o600", user
    secrets = _passwords(creds / "passwords.txt")
    assert len(secrets) == len(users)
    # the launcher logs every child's full command line: no password may be on one
    launcher_log = (run_dir / "logs" / "launcher.log").read_text()
    assert "started agent_2" in launcher_log
    assert not any(s in launcher_log or s in out or s in err for s in secrets)
    _assert_nothing_left(run_dir, port)


@pytest.mark.parametrize("proto", ["tcp", "tls"])
def test_external_router_with_matrpo_access_credentials(tmp_path, proto):
    port = free_port()
    endpoint = f"{proto}/127.0.0.1:{port}"
    access = tmp_path / "access"
    gen = [sys.executable, "-m", "matrpo.access", "--out", str(access), "--agents", "3"]
    gen += ["--run-id", "ext", "--listen", endpoint, *(["--tls"] if proto == "tls" else [])]
    done = subprocess.run(gen, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    router = subprocess.Popen(
        [sys.executable, "-m", "bus.router", "--listen", endpoint,
         "--access", str(access / "zenohd.json5")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        assert wait_until(lambda: port_open(port), 20)
        run_dir = tmp_path / "with"
        code, out, err = _finish(
            _launch(run_dir, "--connect", endpoint, "--credentials", str(access),
                    "--run-id", "ext", "--no-progress")
        )  # fmt: skip
        assert code == 0, err
        assert len((run_dir / "env_server" / "returns.jsonl").read_text().splitlines()) == 2
        _assert_nothing_left(run_dir)
        # negative control: the same router refuses processes without credentials
        cfg = dataclasses.replace(RunConfig(), run_id="ext", start_timeout_s=2.0)
        cfg.save(tmp_path / "fast.json")
        run_dir = tmp_path / "without"
        code, out, err = _finish(
            _launch(run_dir, "--connect", endpoint, "--config", str(tmp_path / "fast.json"),
                    "--no-progress"), timeout=40,
        )  # fmt: skip
        assert code == 1, err
        assert "failed" in err
        # over TLS without credentials there is no CA either: refused before connecting
        refusal = "Unable to connect" if proto == "tcp" else "is TLS but no CA certificate"
        assert refusal in (run_dir / "logs" / "env_server.log").read_text()
        _assert_nothing_left(run_dir)
    finally:
        router.kill()
        router.wait(timeout=10)


def test_embedded_router_refuses_a_tls_listen_endpoint(tmp_path):
    code, _, err = _finish(_launch(tmp_path / "run", "--listen", "tls/127.0.0.1:7447"))
    assert code == 2
    assert "matrpo-access --tls" in err
