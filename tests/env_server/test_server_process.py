"""The env server process over a real router with fake agents on 127.0.0.1.

Checks: a clean run's returns.jsonl (fields, env_steps, team_return recomputed in-process),
malformed action messages dropped and counted without changing the result, a killed agent
named in the failure, and a prompt stop on SIGTERM. Every wait is bounded.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "launcher"))

from fake_agent import fake_actions  # noqa: E402
from launcher_procs import (  # noqa: E402
    kill,
    read_returns,
    recompute,
    small_config,
    spawn,
    start_agent,
    start_router,
    start_server,
)

from bus import (  # noqa: E402
    ActionMsg,
    Bus,
    CtlMsg,
    ObsMsg,
    action_key,
    all_error_keys,
    ctl_key,
    obs_key,
)
from run_contract.plumbing import ExitCode  # noqa: E402
from tests.procs import free_port, leftovers, port_open, wait_until  # noqa: E402

FIELDS = {"iteration", "team_return", "agent_returns", "env_steps", "wall_s", "drops"}


@pytest.fixture
def router(tmp_path):
    port = free_port()
    proc = start_router(port, tmp_path / "router.log")
    try:
        yield f"tcp/127.0.0.1:{port}", port
    finally:
        kill(proc)
        assert wait_until(lambda: not port_open(port), 5), "router port still listening"


def _run(tmp_path, endpoint, *, agent_env=None, during=None, timeout=40.0, **cfg_kw):
    """Start the server and 3 fake agents; call ``during(cfg)`` while they run; reap all."""
    run_dir = tmp_path / "run"
    cfg, cfg_path = small_config(run_dir, **cfg_kw)
    server = start_server(cfg_path, run_dir, endpoint)
    agents = [start_agent(cfg_path, run_dir, endpoint, q, agent_env) for q in range(cfg.agents)]
    procs = [server, *agents]
    try:
        if during is not None:
            during(cfg)
        assert wait_until(lambda: server.poll() is not None, timeout), "server did not finish"
        wait_until(lambda: all(p.poll() is not None for p in agents), 15)
        codes = [p.poll() for p in procs]
    finally:
        for p in procs:
            kill(p)
    assert leftovers(str(run_dir)) == [], "a process of the run is still alive"
    log = (run_dir / "logs" / "env_server.log").read_text()
    return cfg, run_dir, codes, log


def _assert_matches_recomputation(cfg, rows):
    expected = recompute(cfg)
    assert len(rows) == len(expected) == cfg.iterations
    for row, exp in zip(rows, expected, strict=True):
        assert row["team_return"] == pytest.approx(exp["team_return"], abs=1e-9)
        np.testing.assert_allclose(row["agent_returns"], exp["agent_returns"], atol=1e-9)


def test_clean_run_returns_match_in_process_recomputation(tmp_path, router):
    endpoint, _ = router
    done: list[int] = []

    def listen_done(cfg):
        with Bus.client(endpoint, name="listener") as bus:
            bus.subscribe(ctl_key(cfg.run_id, "done"))
            deadline = time.monotonic() + 30
            while len(done) < cfg.iterations and time.monotonic() < deadline:
                item = bus.recv(ctl_key(cfg.run_id, "done"), timeout=0.2)
                if item is not None:
                    done.append(CtlMsg.decode(item[1]).body["iteration"])

    cfg, run_dir, codes, log = _run(tmp_path, endpoint, during=listen_done)
    assert codes == [0, 0, 0, 0], log
    rows = read_returns(run_dir)
    assert [set(r) for r in rows] == [FIELDS] * cfg.iterations
    assert [r["iteration"] for r in rows] == list(range(cfg.iterations))
    assert [r["env_steps"] for r in rows] == [
        cfg.episodes * cfg.steps * (k + 1) for k in range(cfg.iterations)
    ]
    assert all(len(r["agent_returns"]) == cfg.agents for r in rows)
    assert all(r["drops"] == {} for r in rows)
    assert rows[0]["wall_s"] <= rows[1]["wall_s"]
    _assert_matches_recomputation(cfg, rows)
    # every agent saw only its own reward: its own sums equal the server's per-agent return
    for q in range(cfg.agents):
        own = json.loads((run_dir / f"agent_{q}" / "fake_returns.json").read_text())
        np.testing.assert_allclose(own, [r["agent_returns"][q] for r in rows], atol=1e-5)
    assert sorted(done) == list(range(cfg.iterations))
    assert '"run_id": "run"' in log  # the resolved config is logged


def _bad_payloads(cfg, k: int, t: int) -> list[tuple[int, bytes, str]]:
    """(key agent id, payload, expected drop reason) of one injection round at step (k, t)."""
    b = cfg.episodes
    good = ActionMsg(iteration=k, step=t, sender=0, action=fake_actions(cfg.seed, 0, k, t, b, 5))
    raw = good.to_dict()

    def pack(**changes):
        return msgpack.packb({**raw, **changes}, use_bin_type=True)

    def action(**kw):
        fields = dict(iteration=k, step=t, sender=0, action=np.zeros(b, dtype=np.int64))
        fields.update(kw)
        return ActionMsg(**fields).encode()

    short = {"dtype": "<i8", "shape": [b - 1], "data": bytes(8 * (b - 1))}
    floats = {"dtype": "<f4", "shape": [b], "data": np.zeros(b, np.float32).tobytes()}
    return [
        (0, b"\xc1garbage\x00\xff", "garbage"),
        (0, pack(v=99), "version"),
        (0, pack(action=short), "shape"),
        (0, pack(action=floats), "dtype"),
        (7, action(sender=7), "sender"),  # unknown sender on its own key
        (0, action(sender=1), "sender"),  # agent 1's action on agent 0's key
        (0, action(step=t + 1000), "stale"),  # a step that is not the current one
        (0, action(iteration=k + 1000), "stale"),
        (0, action(action=np.full(b, 9, dtype=np.int64)), "value"),  # out of the action range
        (0, good.encode(), "stale"),  # a duplicate of agent 0's real action
    ]


def test_malformed_actions_are_counted_drops_and_change_nothing(tmp_path, router):
    endpoint, _ = router
    expected: dict[str, int] = {}

    def inject(cfg):
        with Bus.client(endpoint, name="injector") as bus:
            watch = obs_key(cfg.run_id, 1)
            bus.subscribe(watch)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                item = bus.recv(watch, timeout=0.2)
                if item is None:
                    continue
                msg = ObsMsg.decode(item[1])
                if msg.step >= cfg.steps - 1:  # the last step's strays might never be read
                    if msg.iteration == cfg.iterations - 1 and msg.step == cfg.steps:
                        return
                    continue
                for q, payload, reason in _bad_payloads(cfg, msg.iteration, msg.step):
                    bus.put(action_key(cfg.run_id, q), payload)
                    expected[reason] = expected.get(reason, 0) + 1

    env = {"FAKE_AGENT_DELAY_S": "0.03"}  # injections land before the agents answer
    cfg, run_dir, codes, log = _run(tmp_path, endpoint, agent_env=env, during=inject)
    assert codes == [0, 0, 0, 0], log
    rows = read_returns(run_dir)
    _assert_matches_recomputation(cfg, rows)
    assert sum(expected.values()) == 10 * cfg.iterations * (cfg.steps - 1)
    assert rows[-1]["drops"] == expected
    assert "dropped message" in log


def _first_error(endpoint: str, errors: list[CtlMsg]):
    """A `during` for `_run`: listen on every ctl/error key and keep the first message."""

    def listen(cfg):
        with Bus.client(endpoint, name="listener") as bus:
            bus.subscribe(all_error_keys(cfg.run_id))
            item = bus.recv(all_error_keys(cfg.run_id), timeout=30)
            if item is not None:
                errors.append(CtlMsg.decode(item[1]))

    return listen


def test_killed_agent_makes_the_server_fail_naming_it(tmp_path, router):
    endpoint, _ = router
    errors: list[CtlMsg] = []
    listen_error = _first_error(endpoint, errors)

    env = {"FAKE_AGENT_DIE": "1:1:3"}  # agent 1 SIGKILLs itself at iteration 1, step 3
    cfg, run_dir, codes, log = _run(tmp_path, endpoint, agent_env=env, during=listen_error)
    assert codes[0] == ExitCode.PEER_FAILURE, log  # the same code as the agents below
    assert codes[2] == -signal.SIGKILL
    assert "lost agent_1" in log
    assert errors and errors[0].op == "error" and errors[0].source == "env"
    assert "agent_1" in errors[0].body["reason"]
    assert codes[1] == codes[3] == ExitCode.PEER_FAILURE  # the others stopped on ctl/error
    assert len(read_returns(run_dir)) == 1  # iteration 0 completed, iteration 1 did not


def test_a_failure_of_its_own_is_put_on_its_error_key_and_stops_the_agents(tmp_path, router):
    endpoint, _ = router
    errors: list[CtlMsg] = []
    listen_error = _first_error(endpoint, errors)

    # where returns.jsonl goes, a directory: the server cannot open it once its agents are up
    (tmp_path / "run" / "env_server" / "returns.jsonl").mkdir(parents=True)
    cfg, run_dir, codes, log = _run(tmp_path, endpoint, during=listen_error)
    assert codes[0] == ExitCode.FAILURE, log
    assert "the env server failed" in log and "Traceback" in log  # its log has the cause
    assert errors and errors[0].op == "error" and errors[0].source == "env"
    assert errors[0].body["reason"].startswith("IsADirectoryError")
    assert codes[1:] == [ExitCode.PEER_FAILURE] * cfg.agents  # they stopped on ctl/error


def test_server_stops_promptly_on_signal_while_it_waits_for_the_router(tmp_path):
    run_dir = tmp_path / "run"
    _, cfg_path = small_config(run_dir, start_timeout_s=60.0)
    server = start_server(cfg_path, run_dir, f"tcp/127.0.0.1:{free_port()}")  # no router
    log = run_dir / "logs" / "env_server.log"
    try:
        # its stop handler is set before the config is logged; the router is tried next (a
        # fixed sleep before the signal lost the race to a slow start beside other tests)
        assert wait_until(lambda: "resolved config" in log.read_text(), 30), log.read_text()
        time.sleep(1.0)  # retrying the router by now
        assert server.poll() is None
        t0 = time.monotonic()
        server.send_signal(signal.SIGTERM)
        assert wait_until(lambda: server.poll() is not None, 10)
        assert time.monotonic() - t0 < 5.0  # not start_timeout_s
        assert server.returncode == 128 + signal.SIGTERM
    finally:
        kill(server)


def test_a_negative_resume_point_is_refused_as_the_agents_refuse_it(tmp_path):
    run_dir = tmp_path / "run"
    _, cfg_path = small_config(run_dir)
    args = ["-m", "env_server.server", "--config", str(cfg_path), "--run-dir", str(run_dir)]
    args += ["--connect", f"tcp/127.0.0.1:{free_port()}", "--resume-from", "-1"]
    server = spawn(args, run_dir / "logs" / "env_server.log")
    try:
        assert wait_until(lambda: server.poll() is not None, 30)  # before any router is tried
        assert server.returncode == ExitCode.USAGE
        assert "--resume-from -1: must be >= 0" in (run_dir / "logs" / "env_server.log").read_text()
    finally:
        kill(server)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_server_stops_promptly_on_signal(tmp_path, router, sig):
    endpoint, _ = router
    run_dir = tmp_path / "run"
    _, cfg_path = small_config(run_dir)
    server = start_server(cfg_path, run_dir, endpoint)  # no agents: it waits for them
    log = run_dir / "logs" / "env_server.log"
    try:
        assert wait_until(lambda: "waiting for agent_0" in log.read_text(), 15), log.read_text()
        t0 = time.monotonic()
        server.send_signal(sig)
        assert wait_until(lambda: server.poll() is not None, 5)
        assert time.monotonic() - t0 < 2.0
        assert server.returncode == 128 + sig
    finally:
        kill(server)
    assert leftovers(str(run_dir)) == []
