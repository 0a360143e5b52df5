"""Sweeps that outlive a session: every run checkpoints each iteration, `--resume` continues it
bit for bit, `--status` reports without starting anything, `--set` reaches every run."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from agent_node.agent import load_checkpoint
from env_server import BatchedEnv
from matrpo import sweep
from matrpo.experiments import FIELDS, main, run_one, run_random
from matrpo.render import load_team
from run_contract.config import RunConfig

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--episodes", "2", "--steps", "10", "--admm-activations", "2", "--hidden", "8"]


def tiny(mode: str, **fields) -> RunConfig:
    cfg = RunConfig(mode=mode, iterations=4, episodes=2, steps=10, **fields)
    return dataclasses.replace(
        cfg,
        update=dataclasses.replace(cfg.update, admm_activations=2),
        network=dataclasses.replace(cfg.network, hidden=(8,)),
    )


class Stop(Exception):
    """Stands for the end of a session in the middle of a run."""


def stop_after(n: int):
    def hook(row: dict) -> None:
        if row["iteration"] + 1 >= n:
            raise Stop

    return hook


def same_state(a, b) -> bool:
    """Checkpoint contents equal to the bit: tensors by torch.equal, the rest by ==."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b, strict=True))
    return a == b


TIMINGS = {"wall_s", "update_s"}
"""the row fields that are clock readings, different in every run."""


def without_wall(rows) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in rows]


def final_states(run_dir: Path, cfg: RunConfig, method: str = "matrpo") -> list[dict]:
    names = sweep.Method(method).learner_names(cfg)
    return [load_checkpoint(run_dir / n / "checkpoint.pt") for n in names]


@pytest.mark.parametrize(
    ("method", "mode", "backend"),
    [
        ("matrpo", "matrpo", "vector"),
        ("centralized", "centralized", "mpe2"),
        ("team_advantage", "independent", "vector"),
        ("one_region", "independent", "vector"),
        ("agent_critics", "centralized", "vector"),
    ],
)
def test_a_run_stopped_after_two_iterations_and_resumed_equals_an_uninterrupted_one(
    tmp_path, method, mode, backend
):
    cfg = tiny(mode, env_backend=backend)
    whole = run_one(method, cfg, tmp_path / "whole")
    with pytest.raises(Stop):
        run_one(method, cfg, tmp_path / "cut", on_row=stop_after(2))
    cut = sweep.RunDir(tmp_path / "cut", cfg, method)
    assert len(cut.rows()) == 2 and cut.resume_point() == 2
    at_two = final_states(cut.path, cfg, method)
    critics = [f"agent_{q}" for q in range(cfg.agents)] if method == "agent_critics" else []
    assert [p.name for p in cut.learners] == critics + cfg.learner_names()
    assert [s["iteration"] for s in at_two] == [2] * len(at_two)
    resumed = run_one(method, cfg, tmp_path / "cut")
    assert len(resumed) == cfg.iterations
    assert without_wall(resumed) == without_wall(whole)
    assert without_wall(cut.rows()) == without_wall(whole)  # rows.jsonl holds each row once
    walls = [r["wall_s"] for r in resumed]
    assert walls == sorted(walls)  # the resumed session's time continues the first one's
    for a, b in zip(
        final_states(tmp_path / "whole", cfg, method),
        final_states(cut.path, cfg, method),
        strict=True,
    ):
        assert a["iteration"] == cfg.iterations
        assert same_state(a, b)
    # the comparison can see a difference: the state at the stop is not the final one
    assert not same_state(at_two, final_states(cut.path, cfg, method))


def test_a_run_of_an_unknown_method_is_a_sweep_error(tmp_path):
    """A manifest of another version naming a method this code lacks: --status reports it."""
    with pytest.raises(sweep.SweepError, match="unknown method 'oracle'"):
        sweep.RunDir(tmp_path / "oracle_seed0", tiny("matrpo"), "oracle")


def test_a_run_killed_between_its_learners_checkpoints_resumes_from_the_last_common_one(tmp_path):
    cfg = tiny("matrpo")
    whole = run_one("matrpo", cfg, tmp_path / "whole")
    with pytest.raises(Stop):
        run_one("matrpo", cfg, tmp_path / "cut", on_row=stop_after(3))
    cut = sweep.RunDir(tmp_path / "cut", cfg, "matrpo")
    # as if killed while writing iteration 3: agents 0 and 1 saved it, agent 2 did not, the
    # row is half written, and an atomic write left its temporary
    (cut.learners[2] / "checkpoints" / "iteration_000003.pt").unlink()
    lines = cut.rows_path.read_text().splitlines(keepends=True)
    cut.rows_path.write_text("".join(lines[:2]) + lines[2][:20])
    (cut.learners[0] / "checkpoints" / "iteration_000004.pt.tmp999").write_bytes(b"torn")
    assert cut.resume_point() == 2
    resumed = run_one("matrpo", cfg, cut.path)
    assert without_wall(resumed) == without_wall(whole)
    assert not (cut.learners[0] / "checkpoints" / "iteration_000004.pt.tmp999").exists()
    for a, b in zip(
        final_states(tmp_path / "whole", cfg), final_states(cut.path, cfg), strict=True
    ):
        assert same_state(a, b)
    assert sorted(p.name for p in (cut.learners[2] / "checkpoints").iterdir()) == [
        "iteration_000003.pt",
        "iteration_000004.pt",
    ]  # the last two kept


def test_the_random_reference_is_deterministic_and_written_once(tmp_path):
    cfg = tiny("matrpo")
    rows = run_random(cfg, tmp_path / "r")
    assert [r["iteration"] for r in rows] == list(range(cfg.iterations))
    assert without_wall(rows) == without_wall(run_random(cfg))  # same values without a folder
    again = run_random(cfg, tmp_path / "r")
    assert again == rows  # read back, not recomputed: even wall_s is the same
    # a run that never completed (a torn file) is computed again, to the same values
    run = sweep.RunDir(tmp_path / "r", cfg, "random")
    run.rows_path.write_text(run.rows_path.read_text()[:-30])
    assert run.resume_point() == 0
    assert without_wall(run_random(cfg, run.path)) == without_wall(rows)
    assert len(run.rows()) == cfg.iterations


@pytest.mark.parametrize("backend", ["vector", "mpe2"])
@pytest.mark.parametrize(
    "task", [{"task": "navigation"}, {"task": "treasure", "hunters": 2, "banks": 1}]
)
def test_an_env_reset_with_the_iteration_seed_needs_no_saved_state(backend, task):
    """Why a checkpoint needs no environment: after any history, reset(seed) steps exactly as
    a new env does, also past automatic episode resets within the iteration."""
    cfg = RunConfig(max_cycles=4, **task)
    make = lambda: BatchedEnv(cfg.task, 3, 7, backend=backend, **cfg.env_kwargs())  # noqa: E731
    used, fresh = make(), make()
    rng = np.random.default_rng(0)
    used.reset(seed=cfg.reset_seed(0))
    for _ in range(6):  # crosses an episode end: the copies' own streams moved on
        used.step(rng.integers(0, 5, size=(3, used.n_agents)))
    seed = cfg.reset_seed(1)
    for a, b in zip(used.reset(seed=seed), fresh.reset(seed=seed), strict=True):
        np.testing.assert_array_equal(a, b)
    for _ in range(9):  # two automatic resets
        actions = rng.integers(0, 5, size=(3, used.n_agents))
        ra, rb = used.step(actions), fresh.step(actions)
        np.testing.assert_array_equal(ra.rewards, rb.rewards)
        for a, b in zip(ra.obs + ra.final_obs, rb.obs + rb.final_obs, strict=True):
            np.testing.assert_array_equal(a, b)
    assert not np.array_equal(used.reset(seed=seed)[0], make().reset(seed=seed + 1)[0])


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def status_of(out: Path, capsys) -> str:
    capsys.readouterr()
    assert main(["--status", str(out)]) == 0
    return capsys.readouterr().out


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.stat().st_size)
        for p in sorted(folder.rglob("*"))
    }


def start_sweep(args: list[str], out: Path, jobs: int, stderr: Any = subprocess.DEVNULL):
    """matrpo-experiment ARGS --jobs JOBS --out OUT as its own process group (a kill of the
    group takes its workers too)."""
    return subprocess.Popen(
        [sys.executable, "-m", "matrpo.experiments", *args, "--jobs", str(jobs), "--out", str(out)],
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=stderr,
    )


def wait_for_rows(proc: subprocess.Popen, rows: Path, n: int, timeout_s: float = 120.0) -> None:
    """Wait until the sweep `proc` has written `n` rows of a run; fail if it exits or stalls."""
    deadline = time.monotonic() + timeout_s
    while not (rows.exists() and rows.read_text().count("\n") >= n):
        assert proc.poll() is None and time.monotonic() < deadline, "the sweep never got going"
        time.sleep(0.005)


def pool_workers(pid: int) -> list[int]:
    """The multiprocessing workers (spawn_main) among the children of process `pid`."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):  # gone meanwhile
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            found.append(int(stat.parent.name))
    return found


def test_a_sweep_whose_worker_is_killed_stops_and_resumes(tmp_path):
    """A worker killed without a word (SIGKILL, the out-of-memory killer) stops the sweep
    with exit 1 naming the unfinished runs; before, the sweep waited for it forever."""
    args = ["--methods", "matrpo", "--seeds", "0", "1", "--iterations", "60", *TINY]
    out, log = tmp_path / "sweep", tmp_path / "sweep.log"
    with log.open("w") as err:
        proc = start_sweep(args, out, 1, stderr=err)
    try:
        rows = out / "runs" / "matrpo_seed0" / "rows.jsonl"
        wait_for_rows(proc, rows, 2)
        workers = pool_workers(proc.pid)
        assert len(workers) == 1, workers
        os.kill(workers[0], signal.SIGKILL)
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("the sweep still waits for its killed worker after 60 s")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    text = log.read_text()
    assert code == 1, text
    assert "a worker process ended without reporting" in text and "matrpo_seed1" in text
    entries = sweep.load_manifest(out)["runs"]
    assert [e["status"] for e in entries if e["method"] == "matrpo"][1] == "pending"
    assert main(["--resume", str(out), "--jobs", "1"]) == 0
    entries = sweep.load_manifest(out)["runs"]
    assert {e["status"] for e in entries} == {"done"}
    counts = {}
    for r in read_csv(out / "returns.csv"):
        counts[r["method"], r["seed"]] = counts.get((r["method"], r["seed"]), 0) + 1
    assert counts == {(m, s): 60 for m in ("random", "matrpo") for s in ("0", "1")}


def test_a_killed_sweep_resumes_to_the_results_of_an_uninterrupted_one(tmp_path, capsys):
    args = ["--methods", "matrpo", "independent", "--seeds", "0", "--iterations", "20", *TINY]
    out = tmp_path / "cut"
    proc = start_sweep(args, out, 1)
    rows = out / "runs" / "matrpo_seed0" / "rows.jsonl"
    wait_for_rows(proc, rows, 2)
    os.killpg(proc.pid, signal.SIGKILL)  # the session ends: no handler, no clean-up
    proc.wait()

    # what the killed session left: the finished runs' rows only, and a manifest that says so
    assert {r["method"] for r in read_csv(out / "returns.csv")} <= {"random"}
    before = snapshot(out)
    text = status_of(out, capsys)
    assert snapshot(out) == before  # --status wrote nothing, started nothing
    manifest = sweep.load_manifest(out)
    entries = manifest["runs"]
    assert [e["name"] for e in entries] == ["random_seed0", "matrpo_seed0", "independent_seed0"]
    assert entries[1]["status"] == entries[2]["status"] == "pending"
    cfgs = [sweep.run_config(e) for e in entries]
    done = len(sweep.RunDir(out / "runs" / "matrpo_seed0", cfgs[1], "matrpo").rows())
    assert 2 <= done < 20
    left = sum(e["iterations"] for e in entries if e["status"] != "done") - done
    assert f"iterations left: {left}" in text
    assert "not started" in text and "no process is running this sweep" in text
    assert "estimated time left" in text and "not yet measured, so not counted: independent" in text

    assert main(["--resume", str(out), "--jobs", "2"]) == 0
    # the uninterrupted runs, here in this process
    ref = tmp_path / "ref"
    want = run_random(cfgs[0], ref / "random")
    want += run_one("matrpo", cfgs[1], ref / "matrpo") + run_one(
        "independent", cfgs[2], ref / "ind"
    )
    got = read_csv(out / "returns.csv")
    assert list(got[0]) == FIELDS
    assert without_wall(got) == [{k: str(v) for k, v in r.items()} for r in without_wall(want)]
    for name, cfg, mine in ((1, cfgs[1], "matrpo"), (2, cfgs[2], "ind")):
        for a, b in zip(
            final_states(ref / mine, cfg),
            final_states(out / "runs" / entries[name]["name"], cfg),
            strict=True,
        ):
            # numpy's and Python's global streams are each process's own (seeded by the OS),
            # and no step draws from them; everything else is equal to the bit
            for state in (a, b):
                del state["global_rng"]["numpy"], state["global_rng"]["python"]
            assert same_state(a, b), entries[name]["name"]
    assert {e["status"] for e in sweep.load_manifest(out)["runs"]} == {"done"}
    assert "resumed: matrpo-experiment --resume" in (out / "commands.txt").read_text()
    assert (out / "summary.txt").exists() and (out / "learning_curves.png").exists()
    after = status_of(out, capsys)
    assert "iterations left: 0" in after and "(3 done)" in after
    # a resume of the finished sweep trains nothing and records no session
    record, returns = (out / "commands.txt").read_text(), (out / "returns.csv").read_text()
    assert main(["--resume", str(out), "--jobs", "2"]) == 0
    assert (out / "commands.txt").read_text() == record
    assert (out / "returns.csv").read_text() == returns
    # matrpo-render plays a run of the sweep
    cfg, team = load_team(out / "runs" / "matrpo_seed0")
    assert cfg == cfgs[1] and team[0].iteration == 20


def test_a_committed_sweep_resumed_from_a_fresh_clone_keeps_its_finished_rows(tmp_path, caplog):
    """A fresh clone has the finished runs only in returns.csv (their folders are not
    committed): resuming keeps their rows, adds the unfinished run's, and refuses to go on
    if a finished run's rows are nowhere (rather than writing returns.csv without them)."""
    import shutil

    out = tmp_path / "sweep"
    args = ["--methods", "matrpo", "--seeds", "0", "1", "--iterations", "2", *TINY]
    assert main([*args, "--jobs", "1", "--out", str(out)]) == 0
    whole = (out / "returns.csv").read_text()
    # the clone: finished runs' folders gone; matrpo seed 1 was still running (one iteration)
    manifest = sweep.load_manifest(out)
    for entry in manifest["runs"]:
        if entry["name"] != "matrpo_seed1":
            shutil.rmtree(out / "runs" / entry["name"])
    seed1 = out / "runs" / "matrpo_seed1" / "rows.jsonl"
    seed1.write_text(seed1.read_text().splitlines(keepends=True)[0])
    manifest["runs"][-1]["status"] = "pending"
    sweep.save_manifest(out, manifest)
    kept = [r for r in read_csv(out / "returns.csv") if (r["method"], r["seed"]) != ("matrpo", "1")]
    with (out / "returns.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(kept)
    assert main(["--resume", str(out), "--jobs", "1"]) == 0
    # random 0, 1 and matrpo 0 kept from returns.csv, matrpo 1 resumed: 2 rows each
    got = read_csv(out / "returns.csv")
    assert len(got) == 8 and without_wall(got) == without_wall(csv.DictReader(io.StringIO(whole)))
    # a finished run whose rows are in neither place
    (out / "returns.csv").unlink()
    assert main(["--resume", str(out), "--jobs", "1"]) == 1
    assert "random_seed0 is done, but neither" in caplog.text
    assert not (out / "returns.csv").exists()


def test_set_reaches_every_run_and_is_recorded_and_resume_keeps_to_the_manifest(tmp_path, capsys):
    out = tmp_path / "s"
    sets = ["--set", "update.beta=3", "--set", "critic.epochs=1", "--set", "schedule=random"]
    args = ["--methods", "matrpo", "--seeds", "0", "1", "--iterations", "1", *TINY, "--jobs", "2"]
    assert main([*args, *sets, "--out", str(out)]) == 0
    shown = capsys.readouterr().out  # each finished run, whatever the log level
    for seed in (0, 1):
        assert f"matrpo-experiment: done: matrpo seed {seed}, final team return" in shown
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["overrides"] == ["update.beta=3", "critic.epochs=1", "schedule=random"]
    assert [e["name"] for e in manifest["runs"]] == [
        "random_seed0",
        "random_seed1",
        "matrpo_seed0",
        "matrpo_seed1",
    ]
    for entry in manifest["runs"]:
        cfg = sweep.run_config(entry)
        assert (cfg.update.beta, cfg.critic.epochs, cfg.schedule) == (3.0, 1, "random")
        assert (cfg.update.admm_activations, cfg.network.hidden) == (2, (8,))  # flags still apply
        assert RunConfig.load(out / "runs" / entry["name"] / "config.json") == cfg
    assert (
        "overrides: update.beta=3 critic.epochs=1 schedule=random"
        in (out / "commands.txt").read_text()
    )

    def refused(argv: list[str]) -> str:
        capsys.readouterr()
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2
        return capsys.readouterr().err

    assert "already holds a sweep" in refused([*args, "--out", str(out)])
    err = refused(["--resume", str(out), "--iterations", "5", "--set", "update.beta=1"])
    assert "takes no arguments that define runs; given: --iterations, --set" in err
    assert "given: --out" in refused(["--resume", str(out), "--out", str(tmp_path / "other")])
    assert "unknown field 'update.betta'" in refused(
        [*args, "--set", "update.betta=1", "--out", "x"]
    )
    assert "set by --seeds" in refused([*args, "--set", "seed=4", "--out", str(tmp_path / "x")])
    assert "not a matrpo-experiment sweep" in refused(["--resume", str(tmp_path / "none")])
    assert not (tmp_path / "x").exists()
    # a second process on the same sweep is refused while the first holds it
    with sweep.sweep_lock(out):
        assert main(["--resume", str(out)]) == 1
        assert "a matrpo-experiment process (pid" in status_of(out, capsys)
    # a resume of a finished sweep trains nothing and keeps the rows
    rows = read_csv(out / "returns.csv")
    assert main(["--resume", str(out), "--jobs", "1"]) == 0
    assert read_csv(out / "returns.csv") == rows and len(rows) == 4


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_to_the_sweep_process_alone_stops_its_workers(tmp_path, sig):
    """`kill PID` of the sweep process (not its group): it stops its workers, exits 128 + N
    and leaves no process behind; the runs resume from their checkpoints."""
    args = ["--methods", "matrpo", "--seeds", "0", "--iterations", "400", *TINY]
    out = tmp_path / "sweep"
    proc = start_sweep(args, out, 1)
    try:
        rows = out / "runs" / "matrpo_seed0" / "rows.jsonl"
        wait_for_rows(proc, rows, 2)
        workers = pool_workers(proc.pid)
        assert len(workers) == 1, workers
        os.kill(proc.pid, sig)
        assert proc.wait(timeout=30) == 128 + sig
        gone = time.monotonic() + 10
        while Path(f"/proc/{workers[0]}").exists() and time.monotonic() < gone:
            time.sleep(0.05)
        assert not Path(f"/proc/{workers[0]}").exists(), "the worker outlived its sweep"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = len(rows.read_text().splitlines())
    assert 2 <= done < 400
    assert sweep.load_manifest(out)["runs"][1]["status"] == "pending"


def test_the_workers_of_a_sweep_killed_without_a_word_end(tmp_path):
    """SIGKILL of the sweep process alone (its workers left running): the worker that trains
    stops after its iteration, and the idle one at once; before, an idle executor worker
    waited on its task queue for ever."""
    args = ["--methods", "matrpo", "--seeds", "0", "--iterations", "400", *TINY]
    out = tmp_path / "sweep"
    proc = start_sweep(args, out, 2)
    workers: list[int] = []
    try:
        rows = out / "runs" / "matrpo_seed0" / "rows.jsonl"
        wait_for_rows(proc, rows, 2)
        workers = pool_workers(proc.pid)
        assert len(workers) == 2, workers  # one trains MATRPO, one is done with the random rows
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        gone = time.monotonic() + 30
        while any(Path(f"/proc/{w}").exists() for w in workers) and time.monotonic() < gone:
            time.sleep(0.05)
        left = [w for w in workers if Path(f"/proc/{w}").exists()]
        assert not left, f"workers outlived their sweep: {left}"
    finally:
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert 2 <= len(rows.read_text().splitlines()) < 400


def test_a_run_waits_for_its_lock_a_bounded_time(tmp_path):
    """A run waits while a worker of an earlier session finishes its iteration, and gives up
    naming the holder when one holds the lock too long (a stopped process)."""
    import fcntl
    import threading

    run = sweep.RunDir(tmp_path / "run", RunConfig(), "matrpo")
    run.path.mkdir()
    holder = (run.path / sweep.RUN_LOCK).open("a+")
    fcntl.flock(holder, fcntl.LOCK_EX)
    holder.write("4242\n")
    holder.flush()
    t0 = time.monotonic()
    held = r"process 4242 has held run.lock for more than 1 s"
    with pytest.raises(sweep.SweepError, match=held), run.locked(wait_s=1.0):
        pass
    assert 1.0 <= time.monotonic() - t0 < 5.0
    # released while the run waits: the run goes on, holding it itself
    threading.Timer(0.6, lambda: fcntl.flock(holder, fcntl.LOCK_UN)).start()
    with run.locked(wait_s=30.0):
        assert (run.path / sweep.RUN_LOCK).read_text() == f"{os.getpid()}\n"
    holder.close()
    # the default wait: at least RUN_LOCK_WAIT_S, longer for a run of slow iterations
    assert run.lock_wait_s() == sweep.RUN_LOCK_WAIT_S
    walls = [10.0, 420.0, 500.0]  # iterations of 10, 410 and 80 s
    run.rows_path.write_text("".join(json.dumps({"iteration": k, "wall_s": w}) + "\n"
                                     for k, w in enumerate(walls)))  # fmt: skip
    assert run.lock_wait_s() == sweep.RUN_LOCK_WAIT_ITERATIONS * 410.0


LOADED_LATE = """
import sys
from pathlib import Path
from matrpo import experiments
from run_contract.config import RunConfig
OURS = ("agent_node", "bus", "env_server", "matrpo", "run_contract", "topology")

def ours():
    return {m for m in sys.modules if m.split(".")[0] in OURS}

experiments.load_training_code()
before = ours()
out = Path(sys.argv[1])
for mode, method in (("matrpo", "matrpo"), ("independent", "independent")):
    cfg = RunConfig(mode=mode, iterations=1, episodes=2, steps=5)
    run = experiments.RunDir(out / "runs" / method, cfg, method)
    experiments.run_one(method, cfg, run.path)
    experiments.keep_final_policies(out, run)
experiments.run_random(RunConfig(iterations=1, episodes=2, steps=5), out / "runs" / "random")
print(sorted(ours() - before))
"""


def test_a_sweep_loads_all_its_training_code_when_it_starts(tmp_path):
    """Nothing a run needs is imported later: a sweep that runs for hours must not take
    modules of a newer checkout beside the ones it started with."""
    done = subprocess.run([sys.executable, "-c", LOADED_LATE, str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout


def test_a_resume_trains_a_failed_run_again_as_pending(tmp_path, monkeypatch):
    from matrpo import experiments

    out = tmp_path / "s"
    args = ["--methods", "matrpo", "--seeds", "0", "--iterations", "1", *TINY, "--jobs", "1"]
    assert main([*args, "--out", str(out)]) == 0
    manifest = sweep.load_manifest(out)
    manifest["runs"][1].update(status="failed", error="AttributeError: an earlier session's")
    sweep.save_manifest(out, manifest)
    seen = []
    monkeypatch.setattr(
        experiments, "train_pending", lambda out, manifest, *rest: seen.append(rest[1]) or 0
    )
    assert main(["--resume", str(out)]) == 0
    assert seen == [[1]]  # it is trained again
    entry = sweep.load_manifest(out)["runs"][1]
    assert entry["status"] == "pending" and "error" not in entry  # --status says so meanwhile


def test_a_failed_run_reports_its_error_and_logs_its_traceback(tmp_path, caplog):
    from matrpo.experiments import run_job, this_session

    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the run's folder goes")
    cfg = RunConfig(iterations=1, episodes=2, steps=4)
    with caplog.at_level("ERROR", logger="matrpo.experiments"):
        index, rows, error = run_job((3, "matrpo", cfg, blocked, this_session()))
    assert (index, rows) == (3, None)
    assert error.startswith(("FileExistsError", "NotADirectoryError")), error
    record = next(r for r in caplog.records if "blocked failed" in r.getMessage())
    assert record.levelname == "ERROR" and record.exc_info is not None


def test_status_estimates_the_hours_left_from_each_method_s_seconds_per_iteration(tmp_path):
    cfg = tiny("matrpo")
    ten = dataclasses.replace(cfg, iterations=10)
    runs = [
        ("matrpo", ten),
        ("matrpo", dataclasses.replace(ten, seed=1)),
        ("independent", dataclasses.replace(ten, mode="independent")),
    ]
    manifest = sweep.new_manifest("matrpo-experiment ...", [], runs, "here")
    manifest["jobs"] = 2
    sweep.save_manifest(tmp_path, manifest)
    run = sweep.RunDir(tmp_path / "runs" / "matrpo_seed0", ten, "matrpo")
    run.path.mkdir(parents=True)
    rows = [{"iteration": k, "wall_s": 1800.0 * (k + 1)} for k in range(2)]
    run.rows_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = sweep.status(tmp_path)
    assert "runs: 3 (1 unfinished, 2 not started)" in text
    assert "iterations left: 28" in text
    # matrpo: 1800 s per iteration measured, 8 + 10 iterations left = 9 h; 2 runs at a time
    assert "9.00 h of run time, about 4.50 h at 2 run(s) at a time" in text
    assert "not yet measured, so not counted: independent" in text
    assert "matrpo-experiment --resume" in text


def test_status_does_not_count_a_paused_session_as_training_time(tmp_path):
    cfg = dataclasses.replace(tiny("matrpo"), iterations=10)
    manifest = sweep.new_manifest("matrpo-experiment ...", [], [("matrpo", cfg)], "here")
    sweep.save_manifest(tmp_path, manifest)
    run = sweep.RunDir(tmp_path / "runs" / "matrpo_seed0", cfg, "matrpo")
    run.path.mkdir(parents=True)
    # 10 s per iteration, but the process was suspended for 600 s during iteration 2
    walls = [10.0, 20.0, 620.0, 630.0, 640.0]
    rows = [{"iteration": k, "wall_s": w} for k, w in enumerate(walls)]
    run.rows_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = sweep.status(tmp_path)
    assert "     10.00" in text  # the run's s/iter: the median step, not 640 / 5 = 128
    # 5 iterations left at 10 s, not at 128 s
    assert "estimated time left: 0.01 h of run time" in text


def test_status_takes_the_pace_of_now_from_the_unfinished_runs(tmp_path):
    """A finished run at 100 s per iteration, an unfinished one that ran 60 iterations at 100 s
    and then 50 at 10 s (a faster code): the 890 iterations left take 10 s each."""
    cfg = dataclasses.replace(tiny("matrpo"), iterations=1000)
    runs = [
        ("matrpo", dataclasses.replace(cfg, iterations=10)),
        ("matrpo", dataclasses.replace(cfg, seed=1)),
    ]
    manifest = sweep.new_manifest("matrpo-experiment ...", [], runs, "here")
    manifest["runs"][0]["status"] = "done"
    sweep.save_manifest(tmp_path, manifest)
    steps = {"matrpo_seed0": [100.0] * 10, "matrpo_seed1": [100.0] * 60 + [10.0] * 50}
    for name, run_cfg in zip(steps, (r[1] for r in runs), strict=True):
        run = sweep.RunDir(tmp_path / "runs" / name, run_cfg, "matrpo")
        run.path.mkdir(parents=True)
        walls = itertools.accumulate(steps[name])
        run.rows_path.write_text(
            "".join(json.dumps({"iteration": k, "wall_s": w}) + "\n" for k, w in enumerate(walls))
        )
    text = sweep.status(tmp_path)
    assert "iterations left: 890" in text
    assert f"estimated time left: {890 * 10 / 3600:.2f} h of run time" in text  # not 890 × 100


def test_status_of_several_sweeps_prints_each(tmp_path, capsys):
    cfg = dataclasses.replace(tiny("matrpo"), iterations=10)
    for name in ("a", "b"):
        manifest = sweep.new_manifest(f"matrpo-experiment {name}", [], [("matrpo", cfg)], "here")
        sweep.save_manifest(tmp_path / name, manifest)
    capsys.readouterr()
    assert main(["--status", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    text = capsys.readouterr().out
    assert f"sweep {tmp_path / 'a'}: matrpo-experiment a" in text
    assert f"sweep {tmp_path / 'b'}: matrpo-experiment b" in text
    assert text.count("iterations left: 10") == 2


def test_a_sweep_entry_written_before_a_field_existed_is_named_on_resume(caplog, monkeypatch):
    from run_contract import config as config_module

    monkeypatch.setattr(config_module, "_WARNED", set())  # warned once per process
    import logging

    from matrpo.sweep import run_config
    from run_contract.config import RunConfig

    saved = RunConfig(iterations=3).to_dict()
    del saved["update"]["primal_cg_iters"]
    with caplog.at_level(logging.WARNING, logger="run_contract.config"):
        assert run_config({"name": "matrpo_seed4", "config": saved}).iterations == 3
    (record,) = caplog.records
    assert "matrpo_seed4" in record.getMessage() and "primal_cg_iters" in record.getMessage()


def test_each_session_that_trains_a_run_records_its_machine_and_the_manifest_keeps_them(
    tmp_path, monkeypatch
):
    from matrpo import experiments

    cfg = tiny("matrpo")
    monkeypatch.setattr(experiments, "machine", lambda: "machine A")
    with pytest.raises(Stop):
        run_one("matrpo", cfg, tmp_path / "run", on_row=stop_after(2))
    monkeypatch.setattr(experiments, "machine", lambda: "machine B")
    run_one("matrpo", cfg, tmp_path / "run")
    run = sweep.RunDir(tmp_path / "run", cfg, "matrpo")
    sessions = run.sessions()
    assert [(s["from_iteration"], s["machine"]) for s in sessions] == [
        (0, "machine A"),
        (2, "machine B"),
    ]
    assert all(s["code"] == experiments.code_version() for s in sessions)
    assert sweep.machine_spans(sessions, cfg.iterations, "?") == [
        (0, 1, "machine A"),
        (2, 3, "machine B"),
    ]
    # training from an earlier iteration again drops the records of the sessions after it
    run.record_session(1, sweep.Session("machine C", "code"))
    assert [s["machine"] for s in run.sessions()] == ["machine A", "machine C"]
    # a complete run called again records nothing (it trains nothing)
    before = run.sessions_path.read_bytes()
    run_one("matrpo", cfg, tmp_path / "run")
    assert run.sessions_path.read_bytes() == before
    run.reset()
    assert run.sessions() == []

    # a sweep takes its session once, as it starts (its spawned workers import the code
    # then), records it in commands.txt and in each run, and keeps each finished run's
    # records in its (committed) manifest
    monkeypatch.setattr(experiments, "machine", lambda: "machine S")
    out = tmp_path / "sweep"
    args = ["--methods", "matrpo", "--seeds", "0", "--iterations", "1", *TINY, "--jobs", "1"]
    assert main([*args, "--out", str(out)]) == 0
    for entry in sweep.load_manifest(out)["runs"]:
        assert [(s["from_iteration"], s["machine"]) for s in entry["sessions"]] == [
            (0, "machine S")
        ], entry["name"]
    assert "machine: machine S\n" in (out / "commands.txt").read_text()


def owner_reference(sessions, iterations, earlier):
    """Per iteration, the machine of the last session written that started at or before it
    (else `earlier`): each session trains over what earlier ones left from its start on.
    Then runs of equal owners: the spans by brute force."""
    owners = []
    for k in range(iterations):
        mine = [s["machine"] for s in sessions if s["from_iteration"] <= k]
        owners.append(mine[-1] if mine else earlier)
    spans = []
    for k, name in enumerate(owners):
        if spans and spans[-1][2] == name:
            spans[-1] = (spans[-1][0], k, name)
        else:
            spans.append((k, k, name))
    return spans


def test_machine_spans_against_a_per_iteration_reference():
    rng = np.random.default_rng(0)
    for _ in range(300):
        iterations = int(rng.integers(0, 12))
        starts = [int(x) for x in rng.integers(0, 14, size=int(rng.integers(0, 5)))]
        sessions = [{"from_iteration": k, "machine": str(rng.choice(list("ABC")))} for k in starts]
        got = sweep.machine_spans(sessions, iterations, "E")
        assert got == owner_reference(sessions, iterations, "E"), (sessions, iterations)
    # a session that trained nothing is not a span; one written later trains over earlier ones
    sessions = [{"from_iteration": 0, "machine": "A"}, {"from_iteration": 0, "machine": "B"}]
    assert sweep.machine_spans(sessions, 3, "E") == [(0, 2, "B")]
    sessions = [{"from_iteration": k, "machine": m} for k, m in ((0, "A"), (5, "B"), (3, "C"))]
    assert sweep.machine_spans(sessions, 8, "E") == [(0, 2, "A"), (3, 7, "C")]


def test_malformed_session_records_are_left_out(tmp_path):
    good = {"from_iteration": 2, "machine": "B", "code": "c"}
    bad = [
        {"from_iteration": True, "machine": "X"},
        {"from_iteration": -1, "machine": "X"},
        {"from_iteration": 1.0, "machine": "X"},
        {"from_iteration": 1},
        ["from_iteration", 1],
    ]
    path = tmp_path / "sessions.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in [*bad, good]) + "{torn")
    assert sweep.read_sessions(path) == [good]
    assert sweep.machine_spans([*bad, good], 4, "E") == [(0, 1, "E"), (2, 3, "B")]
    assert sweep.machine_spans({"not": "a list"}, 4, "E") == [(0, 3, "E")]
    path.write_bytes(b"\xff\xfe not UTF-8\n")
    assert sweep.read_sessions(path) == []
    # a run whose sessions.jsonl is foreign still trains, and records itself
    cfg = dataclasses.replace(tiny("matrpo"), iterations=1)
    run = sweep.RunDir(tmp_path / "run", cfg, "matrpo")
    run.path.mkdir()
    run.sessions_path.write_bytes(b"\xff\xfe")
    run_one("matrpo", cfg, run.path, session=sweep.Session("M", "c"))
    assert [(s["from_iteration"], s["machine"]) for s in run.sessions()] == [(0, "M")]
