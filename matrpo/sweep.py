"""The directory of a `matrpo-experiment` sweep: its manifest, each run's checkpoints and rows,
the locks, and the `--status` report. No torch here, so `--status` starts at once.

Layout::

    <out>/manifest.json           the command, the --set overrides, every run (method, task, N,
                                  seed, iterations, its RunConfig) and its status; atomic writes
    <out>/returns.csv             the rows of every finished run, in the manifest's order
                                  (rewritten atomically each time a run finishes)
    <out>/policies/<name>.pt      a finished run's final policies (`matrpo.policies`)
    <out>/commands.txt            each session's command, the machine, the session's wall time
                                  (a session that finds every run done adds nothing)
    <out>/summary.txt, learning_curves.png   once every run is done
    <out>/runs/sweep.lock         held (flock) by the matrpo-experiment process running the sweep
    <out>/runs/<method>_seed<s>/  one run, the layout of a matrpo-run directory (matrpo-render
                                  plays it):
        config.json               the run's RunConfig
        rows.jsonl                its returns.csv rows so far, one JSON line per iteration
        sessions.jsonl            per session that trained it: the iteration it started at,
                                  the machine and the code (the manifest keeps a finished
                                  run's, as its "sessions")
        agent_<q>/ or central/    checkpoint.pt (the newest) and checkpoints/iteration_<k>.pt
                                  (the last two): policy, critic, optimiser, RNG state (both
                                  kinds for agent_critics: Method.learner_names)
        run.lock                  held (flock) by the worker process training the run

After each iteration a run writes every learner's checkpoint (atomically), then appends its
row to rows.jsonl (the commit: a kill before it leaves the iteration undone), then points
checkpoint.pt at the new checkpoints and prunes. A run resumes at :meth:`RunDir.resume_point`,
the last iteration every learner has a checkpoint of and rows.jsonl has every row before. The
random policy's rows are written once, when its run is complete (it has no learners; cheap to
recompute, and deterministic).
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import os
import re
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import IO, Any

from run_contract import rundir
from run_contract.config import RunConfig
from run_contract.roles import Mode

MANIFEST = "manifest.json"
RUNS = "runs"
POLICIES = "policies"
"""the folder of the finished runs' policy files (`matrpo.policies`)."""
ROWS = "rows.jsonl"
SESSIONS = "sessions.jsonl"
"""per run: the sessions that trained it (`RunDir.record_session`)."""
SWEEP_LOCK = "sweep.lock"
RUN_LOCK = "run.lock"
RUN_LOCK_WAIT_S = 900.0
"""how long a run waits at least for its lock: a worker of an earlier session finishes its
iteration first (the slowest measured, a paper-faithful treasure N = 12 one, took about 370 s
on an idle machine)."""
RUN_LOCK_WAIT_ITERATIONS = 3.0
"""... and at least this many times its slowest recorded iteration (a busy machine)."""
RUN_LOCK_POLL_S = 0.5
"""how often the waiting run tries the lock again."""
FORMAT = 1
"""the manifest's format version."""
RECENT_ITERATIONS = 50
"""`status` estimates a method's pace from this many last iterations of its unfinished runs."""


class Method(StrEnum):
    """What a run of a sweep trains (its `method` in the manifest and in returns.csv)."""

    MATRPO = "matrpo"
    INDEPENDENT = "independent"
    CENTRALIZED = "centralized"
    TEAM_ADVANTAGE = "team_advantage"
    """a diagnostic reference, not decentralized: independent-TRPO agents that all step on
    Σ_q Â^q, what MATRPO's consensus converges to (`inprocess.update_with_team_advantage`)."""
    ONE_REGION = "one_region"
    """a diagnostic reference, not decentralized: the agents' own-observation policies
    stepped on Σ_q Â^q as one product policy under one trust region, Σ_q KL_q ≤ δ, as
    centralized TRPO bounds its one policy (`inprocess.update_with_one_region`)."""
    AGENT_CRITICS = "agent_critics"
    """a diagnostic reference: centralized TRPO (one policy on every observation) stepping on
    Σ_q Â^q from N per-agent critics, each on agent q's own observation and reward, instead
    of on its one critic's team advantage (`inprocess.update_with_agent_critics`)."""
    RANDOM = "random"
    """the uniform-random policy: no learners, the reference line."""

    @property
    def mode(self) -> Mode | None:
        """The RunConfig mode its learners run; None for the random policy."""
        if self is Method.RANDOM:
            return None
        if self in (Method.TEAM_ADVANTAGE, Method.ONE_REGION):
            return Mode.INDEPENDENT
        if self is Method.AGENT_CRITICS:
            return Mode.CENTRALIZED
        return Mode(self.value)

    def learner_names(self, cfg: RunConfig) -> list[str]:
        """The learners of a run (their run-dir folders, in the order of `training`'s list):
        the config's, the per-agent critics' before the centralized learner's for
        `agent_critics`, none for the random policy. The kept policy file holds the acting
        ones, the config's (`matrpo.policies`)."""
        if self is Method.RANDOM:
            return []
        if self is Method.AGENT_CRITICS:
            return [*Mode.INDEPENDENT.learner_names(cfg.agents), *cfg.learner_names()]
        return cfg.learner_names()

    def training(self) -> tuple[Callable[[RunConfig], list[Any]], Callable[..., None]]:
        """(build the learners from a config, one iteration's update): what
        `agent_node.inprocess.train_inprocess` runs for this method."""
        from agent_node import inprocess  # torch: not for --status
        from agent_node.steps import make_learners

        if self is Method.RANDOM:
            raise ValueError("the random policy has no learners to train")
        if self is Method.TEAM_ADVANTAGE:
            return make_learners, inprocess.update_with_team_advantage
        if self is Method.ONE_REGION:
            return make_learners, inprocess.update_with_one_region
        if self is Method.AGENT_CRITICS:
            return inprocess.agent_critic_learners, inprocess.update_with_agent_critics
        return make_learners, inprocess.update_agents


TRAINED = tuple(m for m in Method if m is not Method.RANDOM)
"""the methods `--methods` takes (every sweep adds the random policy itself)."""


class RunStatus(StrEnum):
    """A run's status in the manifest."""

    PENDING = "pending"
    DONE = "done"
    FAILED = "failed"


_TEMPORARY = re.compile(r".+\.tmp\d+")


class SweepError(Exception):
    """A sweep directory that cannot be used as asked (no manifest, busy, inconsistent)."""


def run_name(method: str, seed: int) -> str:
    """The folder of one run under `<out>/runs/`."""
    return f"{method}_seed{seed}"


def policy_file(out: Path, name: str) -> Path:
    """Where the sweep in `out` keeps the final policies of its run `name`."""
    return Path(out) / POLICIES / f"{name}.pt"


# ------------------------------------------------------------------------------------ manifest


def new_manifest(
    command: str, overrides: Sequence[str], runs: Sequence[tuple[str, RunConfig]], machine: str
) -> dict[str, Any]:
    """The manifest of a new sweep of `runs` ((method, RunConfig), in the order of the CSV)."""
    return {
        "format": FORMAT,
        "command": command,
        "overrides": list(overrides),
        "machine": machine,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "jobs": None,
        "runs": [
            {
                "name": run_name(method, cfg.seed),
                "method": method,
                "task": cfg.env_name,
                "n_agents": cfg.agents,
                "seed": cfg.seed,
                "iterations": cfg.iterations,
                "config": cfg.to_dict(),
                "status": RunStatus.PENDING,
            }
            for method, cfg in runs
        ],
    }


def save_manifest(out: Path, manifest: dict[str, Any]) -> None:
    """Write `<out>/manifest.json` atomically (readable: it holds no private data)."""
    text = json.dumps(manifest, indent=2).encode() + b"\n"
    rundir.atomic_write(Path(out) / MANIFEST, text, mode=rundir.PUBLIC_FILE)


def load_manifest(out: Path) -> dict[str, Any]:
    """`<out>/manifest.json`; SweepError if there is none or it is not a sweep's."""
    path = Path(out) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"{path} not found: {out} is not a matrpo-experiment sweep") from None
    except (OSError, ValueError) as err:
        raise SweepError(f"cannot read {path}: {err}") from err
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise SweepError(f"{path}: not a sweep manifest of format {FORMAT}")
    return manifest


@dataclass(frozen=True)
class Session:
    """What a session that trains runs records of itself in each of them."""

    machine: str
    """`run_contract.plumbing.machine()`."""
    code: str
    """the code's version (`matrpo.experiments.code_version()`)."""


def session_records(records: object) -> list[dict[str, Any]]:
    """The well-formed session records of `records` (a manifest entry's "sessions" or a run's
    sessions.jsonl), in their order: dicts with a `from_iteration` that is an int >= 0 and a
    string `machine`; anything else is left out."""
    if not isinstance(records, list):
        return []
    return [
        r
        for r in records
        if isinstance(r, dict)
        and type(r.get("from_iteration")) is int
        and r["from_iteration"] >= 0
        and isinstance(r.get("machine"), str)
    ]


def read_sessions(path: Path) -> list[dict[str, Any]]:
    """The session records of a run's sessions.jsonl, in the order written ([] if there is
    none or it cannot be read); a line that is not a session record is left out."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, ValueError):  # absent, unreadable, not UTF-8: no records
        return []
    records = []
    for line in text.splitlines():
        with contextlib.suppress(ValueError):
            records.append(json.loads(line))
    return session_records(records)


def machine_spans(records: object, iterations: int, earlier: str) -> list[tuple[int, int, str]]:
    """Which machine trained which iterations of a run: [(first, last, machine)] covering
    0..iterations-1, consecutive spans of one machine merged.

    `records` are a run's session records in the order written (`RunDir.record_session`):
    each session trained from its `from_iteration` on, over whatever a session before it had
    trained from there, so a session that trained nothing (the next one starts where it did,
    or it starts at `iterations`) is left out. Iterations before the first record are
    `earlier`'s (the machine the sweep recorded, for sessions before runs recorded theirs)."""
    if iterations <= 0:
        return []
    starts: dict[int, str] = {}
    for s in session_records(records):
        first = s["from_iteration"]
        starts = {k: name for k, name in starts.items() if k < first}
        if first < iterations:
            starts[first] = s["machine"]
    starts.setdefault(0, earlier)
    spans: list[tuple[int, int, str]] = []
    ordered = sorted(starts.items())
    for (first, name), (end, _) in zip(ordered, [*ordered[1:], (iterations, "")], strict=True):
        if spans and spans[-1][2] == name:
            spans[-1] = (spans[-1][0], end - 1, name)
        else:
            spans.append((first, end - 1, name))
    return spans


def run_config(entry: dict[str, Any]) -> RunConfig:
    """The RunConfig a manifest entry records."""
    return RunConfig.from_saved(entry["config"], f"the sweep manifest's run {entry['name']}")


# ------------------------------------------------------------------------------------ one run


class RunDir:
    """`<out>/runs/<name>/`: one run's config, rows and learners' checkpoints.

    `method` 'random' has no learners (its rows are written once, complete)."""

    def __init__(self, path: Path, cfg: RunConfig, method: str) -> None:
        self.path, self.cfg, self.method = Path(path), cfg, method
        try:
            names = Method(method).learner_names(cfg)
        except ValueError as err:
            raise SweepError(f"{self.path}: an unknown method {method!r}") from err
        self.learners = [self.path / name for name in names]
        self.rows_path = self.path / ROWS
        self.sessions_path = self.path / SESSIONS

    def rows(self) -> list[dict[str, Any]]:
        """The rows of iterations 0, 1, ... as far as rows.jsonl has them all (a torn last line
        and anything after a gap are left out)."""
        try:
            text = self.rows_path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return []
        out: list[dict[str, Any]] = []
        for line in text.splitlines(keepends=True):
            try:
                row = json.loads(line) if line.endswith("\n") else None
            except ValueError:
                row = None
            if not isinstance(row, dict) or row.get("iteration") != len(out):
                break
            out.append(row)
        return out

    def sessions(self) -> list[dict[str, Any]]:
        """The sessions that trained this run (`record_session`), oldest first."""
        return read_sessions(self.sessions_path)

    def record_session(self, start: int, session: Session) -> None:
        """Record that `session` trains the run from iteration `start` (atomically); records
        of sessions from `start` on are dropped, their iterations being trained again."""
        kept = [s for s in self.sessions() if s["from_iteration"] < start]
        kept.append(
            {
                "from_iteration": start,
                "machine": session.machine,
                "code": session.code,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            }
        )
        text = "".join(json.dumps(s) + "\n" for s in kept).encode()
        rundir.atomic_write(self.sessions_path, text)

    def check_config(self) -> None:
        """SweepError if the folder holds another run's config.json."""
        path = self.path / "config.json"
        if path.exists() and RunConfig.load(path) != self.cfg:
            raise SweepError(f"{path} is not the config the manifest records for this run")

    def resume_point(self) -> int:
        """The last iteration k that every learner has a checkpoint of and rows.jsonl has
        iterations 0..k-1 of (0: from scratch)."""
        rows = len(self.rows())
        if not self.learners:
            return rows if rows == self.cfg.iterations else 0
        common = set.intersection(*({0, *rundir.completed(d)} for d in self.learners))
        return max(k for k in common if k <= rows)

    def prepare(self, iteration: int) -> None:
        """Before training from `iteration`: write config.json, keep only the rows before it,
        and leave each learner's folder as a learner process does (private, no temporaries,
        no later checkpoints, checkpoint.pt at `iteration`)."""
        self.check_config()
        self.path.mkdir(parents=True, exist_ok=True)
        remove_temporaries(self.path)
        self.cfg.save(self.path / "config.json")
        if iteration == 0:
            self.rows_path.unlink(missing_ok=True)
        else:
            rundir.truncate_jsonl(self.rows_path, iteration)
        for d in self.learners:
            rundir.prepare_learner_dir(d, iteration)

    def reset(self) -> None:
        """Forget any earlier run in this folder (a new sweep reuses an old directory)."""
        (self.path / "config.json").unlink(missing_ok=True)
        self.rows_path.unlink(missing_ok=True)
        self.sessions_path.unlink(missing_ok=True)
        if self.path.is_dir():
            for d in self.path.iterdir():
                if (d / rundir.CHECKPOINT_DIR).is_dir() or (d / rundir.LATEST).exists():
                    rundir.prepare_learner_dir(d, 0)

    def checkpoint_file(self, index: int, iteration: int) -> Path:
        """Where learner number `index` (in id order) keeps its state after `iteration`."""
        return rundir.checkpoint_path(self.learners[index], iteration)

    def commit(self, row: dict[str, Any], iteration: int, rows: IO[str]) -> None:
        """After the learners' checkpoints of `iteration` are written: append the row (the
        commit), then point checkpoint.pt at them and prune."""
        for d in self.learners:
            rundir.fsync_dir(d / rundir.CHECKPOINT_DIR)
        rows.write(json.dumps(row) + "\n")
        rows.flush()
        os.fsync(rows.fileno())
        for i, d in enumerate(self.learners):
            rundir.link_latest(self.checkpoint_file(i, iteration), d / rundir.LATEST)
            rundir.prune(d)

    def open_rows(self) -> IO[str]:
        return rundir.open_private(self.rows_path, "a", encoding="utf-8")

    def write_all_rows(self, rows: Sequence[dict[str, Any]]) -> None:
        """All of a run's rows at once, atomically (the random policy)."""
        text = "".join(json.dumps(r) + "\n" for r in rows).encode()
        rundir.atomic_write(self.rows_path, text)

    def lock_wait_s(self) -> float:
        """How long `locked` waits: RUN_LOCK_WAIT_S, or RUN_LOCK_WAIT_ITERATIONS times the
        run's slowest recorded iteration if longer."""
        walls = [0.0, *(float(r["wall_s"]) for r in self.rows())]
        slowest = max((b - a for a, b in itertools.pairwise(walls)), default=0.0)
        return max(RUN_LOCK_WAIT_S, RUN_LOCK_WAIT_ITERATIONS * slowest)

    @contextlib.contextmanager
    def locked(self, wait_s: float | None = None) -> Iterator[None]:
        """Hold the run's lock while training it: waits up to `wait_s` (default
        `lock_wait_s()`) for a worker of an earlier session that is still finishing its
        iteration (it stops once it sees its sweep process gone); SweepError naming the holder
        if it is held longer (a stopped process)."""
        self.path.mkdir(parents=True, exist_ok=True)
        wait_s = self.lock_wait_s() if wait_s is None else wait_s
        deadline = time.monotonic() + wait_s
        with open(self.path / RUN_LOCK, "a+") as f:
            while True:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() >= deadline:
                        f.seek(0)
                        pid = f.read().strip() or "?"
                        raise SweepError(
                            f"{self.path.name}: process {pid} has held {RUN_LOCK} for more than "
                            f"{wait_s:.0f} s; stop it, then --resume"
                        ) from None
                    time.sleep(RUN_LOCK_POLL_S)
            with _holding(f):
                yield


def remove_temporaries(folder: Path) -> None:
    """Delete what an atomic write killed midway left in `folder` (`*.tmp<pid>` files)."""
    if Path(folder).is_dir():
        for p in Path(folder).iterdir():
            if _TEMPORARY.fullmatch(p.name) and p.is_file():
                p.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------ locks


@contextlib.contextmanager
def sweep_lock(out: Path) -> Iterator[None]:
    """Hold `<out>/runs/sweep.lock` (with this process's id in it) for the whole sweep;
    SweepError if another process holds it."""
    path = Path(out) / RUNS / SWEEP_LOCK
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            pid = f.read().strip() or "?"
            raise SweepError(
                f"another matrpo-experiment process (pid {pid}) is running the sweep in {out}"
            ) from None
        with _holding(f):
            yield


@contextlib.contextmanager
def _holding(f: IO[str]) -> Iterator[None]:
    """With the lock on `f` taken: write this process's id into it, release it on exit."""
    try:
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield
    finally:
        fcntl.flock(f, fcntl.LOCK_UN)


def lock_holder(path: Path) -> str | None:
    """The content (a pid, or '') of lock file `path` if a process holds it, else None."""
    try:
        f = open(path)  # noqa: SIM115 (closed below, after the probe)
    except FileNotFoundError:
        return None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return f.read().strip()
        fcntl.flock(f, fcntl.LOCK_UN)
        return None


# ------------------------------------------------------------------------------------ status


def status(out: Path) -> str:
    """What `matrpo-experiment --status DIR` prints: runs done, running and unfinished, the
    iterations left and the time they will take at the seconds per iteration each method
    has measured (the median of wall-time steps, so that a paused or suspended session does
    not count as training time): over the last RECENT_ITERATIONS of its unfinished runs, the
    pace of now (a faster code, a busier machine), else over all its runs' iterations. Reads
    files only; starts nothing."""
    out = Path(out)
    manifest = load_manifest(out)
    entries = manifest["runs"]
    table, left, measured = [], {}, {}
    per_method: dict[str, list[float]] = {}  # every iteration's seconds, per method
    recent: dict[str, list[float]] = {}  # the last ones of its unfinished runs
    counts = {"done": 0, "running": 0, "unfinished": 0, "not started": 0, "failed": 0}
    for entry in entries:
        run = RunDir(out / RUNS / entry["name"], run_config(entry), entry["method"])
        rows = run.rows()
        total = entry["iterations"]
        done = total if entry["status"] == RunStatus.DONE else len(rows)
        if entry["status"] == RunStatus.DONE:
            state = "done"
        elif lock_holder(run.path / RUN_LOCK) is not None:
            state = "running"  # a worker holds the run's lock
        elif entry["status"] == RunStatus.FAILED:
            state = "failed"
        else:
            state = "unfinished" if rows else "not started"
        counts[state] += 1
        walls = [0.0, *(float(r["wall_s"]) for r in rows)]
        steps = [b - a for a, b in itertools.pairwise(walls)]
        per_method.setdefault(entry["method"], []).extend(steps)
        if entry["status"] != RunStatus.DONE:
            recent.setdefault(entry["method"], []).extend(steps[-RECENT_ITERATIONS:])
        left[entry["name"]] = (entry["method"], total - done)
        per_iter = f"{statistics.median(steps):9.2f}" if steps else f"{'–':>9s}"
        table.append(f"  {entry['name']:24s} {state:12s} {done:>6d}/{total:<6d} {per_iter}")
    for method, steps in per_method.items():
        steps = recent.get(method) or steps
        if steps:
            measured[method] = statistics.median(steps)
    holder = lock_holder(out / RUNS / SWEEP_LOCK)
    lines = [f"sweep {out}: {manifest['command']}"]
    if manifest.get("overrides"):
        lines.append(f"  overrides: {' '.join(manifest['overrides'])}")
    summary = ", ".join(f"{n} {state}" for state, n in counts.items() if n)
    lines.append(f"runs: {len(entries)} ({summary})")
    if holder is not None:
        lines.append(f"a matrpo-experiment process (pid {holder or '?'}) is running this sweep")
    elif counts["done"] < len(entries):
        lines.append(f"no process is running this sweep: matrpo-experiment --resume {out}")
    lines += [f"  {'run':24s} {'status':12s} {'iterations':>13s} {'s/iter':>9s}", *table]
    remaining = sum(n for _, n in left.values())
    lines.append(f"iterations left: {remaining}")
    if remaining:
        seconds = sum(n * measured[m] for m, n in left.values() if n and m in measured)
        unmeasured = sorted({m for m, n in left.values() if n and m not in measured})
        unfinished = sum(1 for _, n in left.values() if n)
        jobs = max(1, min(int(manifest.get("jobs") or 1), unfinished))
        text = (
            f"estimated time left: {seconds / 3600:.2f} h of run time, about "
            f"{seconds / 3600 / jobs:.2f} h at {jobs} run(s) at a time "
            "(from each method's measured seconds per iteration: the last "
            f"{RECENT_ITERATIONS} of its unfinished runs, else all)"
        )
        if unmeasured:
            text += f"; not yet measured, so not counted: {', '.join(unmeasured)}"
        lines.append(text)
    return "\n".join(lines) + "\n"
