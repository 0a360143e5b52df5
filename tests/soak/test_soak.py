"""Soak test (issue 7 item 5), on demand: ``.venv/bin/python -m pytest -m slow tests/soak -s``.

One real, authenticated ``matrpo-run`` of 50 short iterations (navigation, N = 3 ring) while a
separate injector process (``tests/soak/forger.py``) holding agent_1's valid credentials forges
messages all the time; agent_1 is SIGKILLed at about iteration 20, the run stops naming it, and
``matrpo-run --resume`` completes it, forged at again. The peak memory of every process of both
parts is sampled from /proc and printed as a table (also written to
``<tmp>/peak_memory.json``, and to ``$SOAK_REPORT`` if set; ``benchmarks/soak.py`` prints it).

What is asserted, and why it is honest:

- outsiders (no credentials, a wrong password, an unknown user) are refused at open, and
  agent_1's credentials read nothing of agent_0's observation or action keys;
- forged malformed messages on keys agent_1 may use are dropped and counted by their receivers
  (``drops`` > 0 in agent_0's, agent_2's and the env server's files, in both parts), and every
  drop any process logged is on one of those keys: so none of the forged messages (malformed or
  plausible) on the keys agent_1 may *not* put reached a process;
- the run completes: every iteration 0..49 once in ``returns.jsonl`` and in each agent's
  ``metrics.jsonl``, and the final parameters equal the in-process reference run of the same
  config (allclose 1e-6): since the forger sends only malformed messages where it is allowed and
  anything where it is denied, a single forged message that got in and was used would show;
- no process is left behind after either part;
- memory: every process stays below 1.5 GB, and the resumed part (which runs more iterations
  than the first) shows no steady growth: each process's peak in the resumed part is at most
  1.25 x its peak in the first part + 50 MB (the launcher: its resident set while iterations
  run, as only the completed part plots the learning curve), and the resident set of each
  process but the launcher during the last 5 resumed iterations is at most 20 MB above its
  maximum during resumed iterations 3-8 (after start-up; ~25 iterations apart, so about 1 MB
  per iteration).

Not sent: a well-formed LinkMsg of the activation in progress on agent_1's own link key, which
the receivers would accept (a documented limit: authorisation is per key, not per content).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from bus.access import credentials_file, load_credentials
from run_contract.config import RunConfig
from tests.integration.cluster import launch, processes_mentioning, run_to_end, stop
from tests.integration.test_faults import (
    assert_every_checkpoint_complete,
    assert_same_as,
    child_pid,
    iterations_of,
    kill_group,
    launcher_message,
    pid_alive,
    reference,
    states_of,
    wait_iterations,
)
from tests.procs import free_port, wait_until

from .forger import allowed_targets
from .memory import MemoryMonitor, Peak, as_json, early_late_mb, format_table

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
N, ITERATIONS, KILL_AT = 3, 50, 20
SOAK = ["--task", "navigation", "--agents", str(N), "--episodes", "4", "--steps", "25",
        "--admm-activations", "6", "--seed", "11", "--grace-s", "5"]  # fmt: skip
PART_S = 420.0
"""bound on each part of the run (the machine is shared: generous)."""
LIMIT_MB = 1536
GROWTH_MB = 20
"""allowed RSS growth from resumed iterations 3-8 to the last 5 (~25 iterations apart): a leak
of about 1 MB per iteration would exceed it."""
PROCESSES = ["launcher", "router", "env_server", *(f"agent_{q}" for q in range(N))]


def start_forger(run_dir: Path, endpoint: str, out: Path, previous: str | None) -> subprocess.Popen:
    """The injector, once this launch's credentials are written (other than `previous`)."""
    path = credentials_file(run_dir / "credentials", "agent_1")

    def fresh() -> bool:
        try:
            return (run_dir / "config.json").exists() and (
                load_credentials(path)["password"] != previous
            )
        except (OSError, ValueError):
            return False  # not written yet, or half-written

    assert wait_until(fresh, 120, poll=0.05), "the launcher wrote no fresh credentials"
    log = (out.with_suffix(".log")).open("w")
    cmd = [sys.executable, "-m", "tests.soak.forger", "--endpoint", endpoint,
           "--run-dir", str(run_dir), "--out", str(out), "--max-s", str(PART_S)]  # fmt: skip
    return subprocess.Popen(
        cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )


def stop_forger(proc: subprocess.Popen, out: Path) -> dict:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    finally:
        stop(proc)
    assert proc.returncode == 0, out.with_suffix(".log").read_text()
    return json.loads(out.read_text())


def check_forger(stats: dict) -> None:
    assert all(stats["refused_at_start"].values()), stats["refused_at_start"]
    assert stats["rounds"] >= 10, stats["rounds"]  # it forged during the run, not just once
    assert stats["own_obs_received"] > 0  # agent_1's credentials work for agent_1's keys ...
    assert stats["own_obs_malformed"] == 0  # (its forged observations never came back)
    assert set(stats["denied_received"].values()) == {0}, stats["denied_received"]  # ... only


def last_drops(run_dir: Path) -> dict[str, float]:
    """Each receiver's drop count in its last line (counted since its process started)."""
    out = {}
    for name in ("agent_0", "agent_2"):
        rows = (run_dir / name / "metrics.jsonl").read_text().splitlines()
        out[name] = json.loads(rows[-1])["bus/drops"]
    rows = (run_dir / "env_server" / "returns.jsonl").read_text().splitlines()
    out["env_server"] = sum(json.loads(rows[-1])["drops"].values())
    return out


def logged_drop_keys(run_dir: Path) -> dict[str, set[str]]:
    """Per process, the keys of every drop it logged (both parts: logs are appended)."""
    pattern = re.compile(r"dropped message on '([^']+)'")
    return {
        log.stem: set(pattern.findall(log.read_text())) for log in (run_dir / "logs").glob("*.log")
    }


def iterations_done(run_dir: Path) -> Callable[[], int]:
    """Lines in the env server's returns.jsonl (the run's progress), for the memory monitor."""
    path = run_dir / "env_server" / "returns.jsonl"

    def done() -> int:
        try:
            return path.read_bytes().count(b"\n")
        except OSError:
            return 0

    return done


def check_growth(first: dict[str, Peak], resumed: dict[str, Peak]) -> None:
    """No steady growth: the resumed part runs more iterations than the first, on the same
    processes' code; and within it, the late iterations use no more than the early ones."""
    for name in PROCESSES:
        a, b = first[name].hwm_kb / 1024, resumed[name].hwm_kb / 1024
        if name == "launcher":
            # only a completed run plots (matplotlib, scipy: about 90 MB) after its last
            # iteration, and the first part is stopped by the kill: compare the resumed part's
            # resident set while iterations were still running
            series = resumed[name].rss_series
            last = max(d for _, _, d in series)
            b = max(kb for _, kb, d in series if d < last) / 1024
        assert b <= 1.25 * a + 50, f"{name}: peak {a:.0f} MB, then {b:.0f} MB after resume"
    for name in PROCESSES[1:]:  # the launcher plots (imports matplotlib) after the last one
        early, late = early_late_mb(resumed[name].rss_series)
        assert early > 0 and late > 0, (name, len(resumed[name].rss_series))
        assert late <= early + GROWTH_MB, f"{name}: RSS {early:.0f} -> {late:.0f} MB"


def test_soak_forged_messages_and_an_agent_restart(tmp_path):
    began = time.monotonic()
    run_dir = tmp_path / "soak"
    parts: dict[str, dict[str, Peak]] = {}
    forged: dict[str, dict] = {}
    monitors: list[MemoryMonitor] = []
    procs: list[subprocess.Popen] = []
    try:
        # ---- part 1: until agent_1 is killed at about iteration KILL_AT
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = launch(run_dir, *SOAK, "--iterations", str(ITERATIONS), "--listen", endpoint)
        procs.append(proc)
        monitors.append(MemoryMonitor(proc.pid, iterations_done(run_dir), max_s=PART_S).start())
        out1 = tmp_path / "forger_first.json"
        forger = start_forger(run_dir, endpoint, out1, previous=None)
        procs.append(forger)
        monitors[-1].extra = (forger.pid,)
        victim, router = child_pid(run_dir, "agent_1"), child_pid(run_dir, "router")
        wait_iterations(run_dir, "agent_1", KILL_AT, proc, timeout=PART_S)
        kill_group(victim)
        code, out = run_to_end(proc, timeout=120)
        parts["first"] = monitors[-1].stop()
        forged["first"] = stop_forger(forger, out1)
        assert code == 1, out
        message = launcher_message(out)
        assert "agent_1 failed (killed by SIGKILL)" in message, message
        assert processes_mentioning(str(run_dir)) == [] and not pid_alive(router)
        assert_every_checkpoint_complete(run_dir, killed_pids={victim})
        done = iterations_of(run_dir / "env_server" / "returns.jsonl")
        assert KILL_AT - 1 <= len(done) < ITERATIONS, done
        drops_first = last_drops(run_dir)
        password = load_credentials(credentials_file(run_dir / "credentials", "agent_1"))
        part1_s = time.monotonic() - began

        # ---- part 2: --resume to the end, forged at again (a fresh router, fresh passwords)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = launch(run_dir, "--resume", "--listen", endpoint, "--grace-s", "5")
        procs.append(proc)
        monitors.append(MemoryMonitor(proc.pid, iterations_done(run_dir), max_s=PART_S).start())
        out2 = tmp_path / "forger_resumed.json"
        forger = start_forger(run_dir, endpoint, out2, previous=password["password"])
        procs.append(forger)
        monitors[-1].extra = (forger.pid,)
        code, out = run_to_end(proc, timeout=PART_S)
        parts["resumed"] = monitors[-1].stop()
        forged["resumed"] = stop_forger(forger, out2)
        assert code == 0, out
        start = int(re.search(r"resuming \S+ at iteration (\d+)", out).group(1))
        assert KILL_AT - 2 <= start <= len(done), out
    finally:
        for monitor in monitors:
            monitor.stop()
        for p in procs:
            stop(p)
    run_s = time.monotonic() - began

    # ---- the report (printed with -s, and kept as JSON)
    report = as_json(parts)
    summary = {"peak_memory": report, "forger": forged, "resumed_at": start,
               "part1_s": round(part1_s, 1), "run_s": round(run_s, 1),
               "drops_first": drops_first, "drops_resumed": last_drops(run_dir)}  # fmt: skip
    text = json.dumps(summary, indent=2, sort_keys=True) + "\n"
    (tmp_path / "peak_memory.json").write_text(text)
    if os.environ.get("SOAK_REPORT"):
        Path(os.environ["SOAK_REPORT"]).write_text(text)
    headline = (
        f"soak: {ITERATIONS} iterations, agent_1 killed after iteration {len(done)}, resumed at "
        f"{start}; {run_s:.0f} s; forger rounds {forged['first']['rounds']} + "
        f"{forged['resumed']['rounds']}; drops {drops_first} / {summary['drops_resumed']}"
    )
    print(f"\n{headline}\n{format_table(report)}")  # noqa: T201 - the test's report (-s)

    # ---- the run completed, untouched by the forger
    assert processes_mentioning(str(run_dir)) == []
    assert not any(pid_alive(p.pid) for p in procs)
    for stats in forged.values():
        check_forger(stats)
    for when, drops in (("first", drops_first), ("resumed", summary["drops_resumed"])):
        assert all(v > 0 for v in drops.values()), (when, drops)
    run = RunConfig.load(run_dir / "config.json").run_id
    allowed = {k.split("#")[0] for k in allowed_targets(run)}
    logged = logged_drop_keys(run_dir)
    stray = {name: keys - allowed for name, keys in logged.items() if keys - allowed}
    assert stray == {}, f"drops on keys agent_1 may not put (the router let them in): {stray}"
    assert f"matrpo/{run}/link/0-1/1" in logged["agent_0"], logged
    assert f"matrpo/{run}/link/1-2/1" in logged["agent_2"], logged
    assert f"matrpo/{run}/scale/1" in logged["agent_2"], logged
    assert f"matrpo/{run}/agent/1/action" in logged["env_server"], logged
    assert_same_as(run_dir, states_of(reference(run_dir)), ITERATIONS)
    assert_every_checkpoint_complete(run_dir)

    # ---- memory
    for part, peaks in parts.items():
        assert set(PROCESSES) <= set(peaks), (part, sorted(peaks))
        for name, peak in peaks.items():
            assert peak.hwm_kb / 1024 < LIMIT_MB, (part, name, peak.hwm_kb)
    check_growth(parts["first"], parts["resumed"])
