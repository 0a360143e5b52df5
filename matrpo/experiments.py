"""Method × task × seed experiments: team return per iteration to CSV, plotted with 95% bands.

`matrpo-experiment --methods matrpo independent centralized --task navigation --agents 3
--seeds 0 1 2 --iterations 100 --out results/nav3` trains every combination through the
in-process path (which the equivalence tests prove identical to the multi-process run), a
uniform-random policy as the reference line, `--jobs` runs at a time (one process and one
torch thread each), and writes

    <out>/manifest.json     the sweep: the command, the --set overrides, every run's method,
                            task, N, seed and RunConfig, and its status
    <out>/returns.csv       method,task,n_agents,seed,iteration,env_steps,team_return,wall_s,
                            admm_residual,kl,acting_kl,update_s: every finished run's rows
                            (rewritten, atomically,
                            as each run finishes, so it can be committed at any time)
    <out>/commands.txt      each session's exact command line, the machine, the code (git
                            commit) and its wall time (of each session that trains)
    <out>/learning_curves.png  mean and 95% confidence band per method (Student t over seeds)
    <out>/summary.txt       final returns per method and the gap MATRPO closes
    <out>/runs/<method>_seed<s>/  config.json, rows.jsonl (the rows so far) and each learner's
                            checkpoint after every iteration, the layout of a `matrpo-run`
                            directory (so `matrpo-render` plays it); see `matrpo.sweep`

A sweep outlives its session: `matrpo-experiment --resume <out>` continues every unfinished run
from its last checkpoint (policy, critic, optimiser and RNG state, and the rows so far; the
environment is reseeded at every iteration, so it needs none), and a resumed run equals an
uninterrupted one bit for bit. `matrpo-experiment --status <out>` prints the runs done,
running and unfinished, the iterations left and the hours they will take, starting nothing.

The CSV also carries, per iteration and averaged over the learners, `admm_residual` (the
consensus residual at each agent's last ADMM activation, MATRPO only), `kl` (the exact KL of
the update), `acting_kl` (MATRPO: the acting head's alone) and `update_s` (seconds of the
policy step, `time/policy_step_s`: the TRPO step, or the agent's share of the ring's ADMM; not
the critic fit), the diagnostics that explain a gap between MATRPO and centralized TRPO and
what it costs.

Hyperparameters default to the paper's Table I for the task and size (`paper_update`); the
flags override them, and `--set SECTION.FIELD=VALUE` (repeatable; `update.beta=3`,
`critic.epochs=10`, `schedule=random`) sets any field of every run's RunConfig last
(`run_contract.config.with_overrides`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import importlib.metadata
import io
import logging
import multiprocessing
import multiprocessing.connection
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from matrpo import sweep
from matrpo.sweep import (
    MANIFEST,
    RUNS,
    TRAINED,
    Method,
    RunDir,
    RunStatus,
    Session,
    SweepError,
)
from run_contract.cli import DefaultsHelpFormatter, json_object
from run_contract.config import (
    MODES,
    TASKS,
    OverrideError,
    RunConfig,
    paper_table_help,
    paper_update,
    with_overrides,
)
from run_contract.hyperparameters import NetworkConfig, UpdateConfig
from run_contract.plumbing import ExitCode, exit_on_stop_signal, machine, on_stop_signals
from run_contract.rundir import PUBLIC_FILE, atomic_write
from run_contract.tasks import Task

if TYPE_CHECKING:
    from agent_node.inprocess import IterationResult

log = logging.getLogger("matrpo.experiments")

FIELDS = [
    "method",
    "task",
    "n_agents",
    "seed",
    "iteration",
    "env_steps",
    "team_return",
    "wall_s",
    "admm_residual",
    "kl",
    "acting_kl",
    "update_s",
]
CONFIDENCE = 0.95


def mean_metric(metrics: Sequence[dict[str, float]], name: str) -> float | str:
    """The mean of metric `name` over the learners that logged it ('' when none did)."""
    values = [m[name] for m in metrics if name in m]
    return float(np.mean(values)) if values else ""


class Orphaned(RuntimeError):
    """The sweep process that started this worker is gone: stop (the work is checkpointed)."""


def iteration_row(cfg: RunConfig, method: str, r: IterationResult, wall_offset: float) -> dict:
    """The CSV row of one trained iteration (`wall_offset`: the run's time before resuming)."""
    return row(
        cfg,
        method,
        r.iteration,
        r.env_steps,
        r.team_return,
        wall_offset + r.wall_s,
        mean_metric(r.agent_metrics, "admm/residual_last"),
        mean_metric(r.agent_metrics, "trpo/kl"),
        mean_metric(r.agent_metrics, "trpo/acting_kl"),
        mean_metric(r.agent_metrics, "time/policy_step_s"),
    )


def run_one(
    method: str,
    cfg: RunConfig,
    run_dir: Path | None = None,
    on_row: Callable[[dict], None] | None = None,
    session: Session | None = None,
) -> list[dict]:
    """Train one (method, seed) in this process; the rows of its learning curve.

    With `run_dir` (`matrpo.sweep.RunDir`'s layout) the run continues from its last checkpoint
    there, if any, checkpoints every learner after every iteration and records each row, so
    that a run stopped at any moment and called again ends exactly as an uninterrupted one;
    unless the run is complete, `session` (default: `this_session()`) is recorded in it.
    `on_row` is called with each new row once it is committed."""
    import torch

    from agent_node import inprocess
    from agent_node.agent import load_checkpoint

    if cfg.mode != Method(method).mode:
        raise ValueError(f"method {method!r} does not run with mode {cfg.mode!r}")
    make, update = Method(method).training()
    torch.set_num_threads(cfg.torch_threads)
    agents = make(cfg)
    if run_dir is None:
        rows: list[dict] = []

        def record(r: IterationResult) -> None:
            rows.append(iteration_row(cfg, method, r, 0.0))
            if on_row is not None:
                on_row(rows[-1])

        inprocess.train_inprocess(cfg, record, agents=agents, update=update)
        return rows

    run = RunDir(run_dir, cfg, method)
    parent = multiprocessing.parent_process()  # None unless in a pool worker
    with run.locked():
        start = run.resume_point()
        for i, agent in enumerate(agents):
            if start:
                path = run.checkpoint_file(i, start)
                agent.load_state_dict(load_checkpoint(path))  # data only: no pickled code
                if agent.iteration != start:
                    raise SweepError(f"{path} holds iteration {agent.iteration}, not {start}")
        run.prepare(start)
        if start < cfg.iterations:
            run.record_session(start, session or this_session())
        rows = run.rows()
        offset = float(rows[-1]["wall_s"]) if rows else 0.0
        if start:
            log.info("%s: resumed at iteration %d", run.path.name, start)

        with run.open_rows() as out:

            def commit(r: IterationResult) -> None:
                new = iteration_row(cfg, method, r, offset)
                for i, agent in enumerate(agents):
                    agent.save_checkpoint(run.checkpoint_file(i, agent.iteration))
                run.commit(new, r.iteration + 1, out)
                rows.append(new)
                if on_row is not None:
                    on_row(new)
                if parent is not None and not parent.is_alive():
                    raise Orphaned(f"{run.path.name}: the sweep process is gone; stopping")

            inprocess.train_inprocess(cfg, commit, agents=agents, update=update)
    return rows


def run_random(
    cfg: RunConfig, run_dir: Path | None = None, session: Session | None = None
) -> list[dict]:
    """The uniform-random joint policy's team return, one row per iteration's episodes.

    Deterministic (seeded by the run seed, the env reset at every iteration); with `run_dir`
    the rows are written there once complete (`session`, default `this_session()`, recorded
    in it), and a complete run's rows are read back."""
    if run_dir is None:
        return random_rows(cfg)
    run = RunDir(run_dir, cfg, Method.RANDOM)
    with run.locked():
        if run.resume_point() == cfg.iterations:
            run.check_config()
            return run.rows()
        run.prepare(0)
        run.record_session(0, session or this_session())
        rows = random_rows(cfg)
        run.write_all_rows(rows)
    return rows


def random_rows(cfg: RunConfig) -> list[dict]:
    from env_server.random_policy import random_team_returns

    return [
        row(cfg, Method.RANDOM, k, cfg.samples * (k + 1), team, wall)
        for k, (team, wall) in enumerate(random_team_returns(cfg))
    ]


def run_job(
    job: tuple[int, str, RunConfig, Path, Session],
) -> tuple[int, list[dict] | None, str | None]:
    """One run of a sweep in a pool worker: (its index, its rows or None, the error or None)."""
    index, method, cfg, run_dir, session = job
    _TRAINING.set()
    try:
        if method == Method.RANDOM:
            return index, run_random(cfg, run_dir, session), None
        return index, run_one(method, cfg, run_dir, session=session), None
    except Orphaned as err:  # nobody to report to; the next --resume continues the run
        log.warning("%s", err)
        logging.shutdown()
        os._exit(ExitCode.FAILURE)
    except Exception as err:  # reported by the sweep, which carries on with the other runs
        log.error("%s failed", run_dir.name, exc_info=True)  # the traceback, in the sweep's log
        return index, None, "".join(traceback.format_exception_only(err)).strip()
    finally:
        _TRAINING.clear()


TRAINING_CODE = (
    "agent_node.inprocess",
    "agent_node.agent",
    "agent_node.steps",
    "env_server.random_policy",
    "env_server.vector",
    "matrpo.policies",
)
"""what a sweep trains with and imports only when it trains (`--status` needs no torch)."""


def load_training_code() -> None:
    """Import all of `TRAINING_CODE` now, as a sweep starts: a process that ran for hours and
    imported a module only at its first use would take whatever the checkout holds by then,
    and a worker of old modules and new ones fails (an update merged into the checkout of
    running sweeps did that: 'str' object has no attribute 'uses_fisher')."""
    for name in TRAINING_CODE:
        importlib.import_module(name)


_TRAINING = threading.Event()
"""set while this worker trains a run (`run_job`)."""
ORPHAN_POLL_S = 1.0
"""how often a worker whose sweep process is gone checks whether its run has stopped."""


def _worker_init(level: str) -> None:
    """Pool workers: the sweep's log level, the training code loaded at once; Ctrl-C is the
    sweep process's to handle; and a watch on the sweep process (`_exit_when_orphaned`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    load_training_code()
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_when_orphaned, args=(parent.sentinel,), daemon=True).start()


def _exit_when_orphaned(sentinel: int) -> None:
    """Once the sweep process is gone (killed without a word), end this worker when it is not
    training: an idle executor worker waits on its task queue for ever. A worker that trains
    stops after its iteration (`run_one`: Orphaned), keeping it."""
    multiprocessing.connection.wait([sentinel])
    while _TRAINING.is_set():
        time.sleep(ORPHAN_POLL_S)
    logging.shutdown()
    os._exit(ExitCode.FAILURE)


def row(
    cfg: RunConfig,
    method: str,
    iteration: int,
    env_steps: int,
    team_return: float,
    wall_s: float,
    admm_residual: float | str = "",
    kl: float | str = "",
    acting_kl: float | str = "",
    update_s: float | str = "",
) -> dict:
    return {
        "method": method,
        "task": cfg.env_name,
        "n_agents": cfg.agents,
        "seed": cfg.seed,
        "iteration": iteration,
        "env_steps": env_steps,
        "team_return": team_return,
        "wall_s": round(wall_s, 3),
        "admm_residual": admm_residual,
        "kl": kl,
        "acting_kl": acting_kl,
        "update_s": update_s,
    }


def student_t_quantile(p: float, dof: float) -> float:
    """Two-sided Student t quantile (scipy), for confidence bands over few seeds."""
    from scipy import stats

    return float(stats.t.ppf(p, dof))


def confidence_band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and half-width of the 95% interval over axis 0 (seeds); zero width for one seed."""
    mean = values.mean(0)
    n = values.shape[0]
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = values.std(0, ddof=1) / np.sqrt(n)
    return mean, student_t_quantile(0.5 + CONFIDENCE / 2, n - 1) * sem


def final_returns(rows: Sequence[dict], fraction: float = 0.1) -> dict[str, tuple[float, float]]:
    """Per method: mean team return over the last `fraction` of iterations, averaged per seed,
    then its mean and 95% half-width across seeds."""
    out = {}
    for method in sorted({r["method"] for r in rows}):
        mine = [r for r in rows if r["method"] == method]
        n_iter = max(int(r["iteration"]) for r in mine) + 1
        first = n_iter - max(1, round(n_iter * fraction))
        per_seed = [
            np.mean(
                [
                    float(r["team_return"])
                    for r in mine
                    if r["seed"] == seed and int(r["iteration"]) >= first
                ]
            )
            for seed in sorted({r["seed"] for r in mine})
        ]
        mean, half = confidence_band(np.array(per_seed)[:, None])
        out[method] = (float(mean[0]), float(half[0]))
    return out


def summary(rows: Sequence[dict]) -> str:
    """The final returns table and the fraction of the random → centralized gap MATRPO closes."""
    final = final_returns(rows)
    lines = ["method        final team return (last 10% of iterations, mean ± 95% half-width)"]
    lines += [f"{m:13s} {mean:9.2f} ± {half:.2f}" for m, (mean, half) in final.items()]
    if {Method.RANDOM, Method.CENTRALIZED, Method.MATRPO} <= set(final):
        rnd, cen, mat = (final[m][0] for m in (Method.RANDOM, Method.CENTRALIZED, Method.MATRPO))
        share = f"{(mat - rnd) / (cen - rnd):.1%}" if cen != rnd else "n/a (no gap)"
        lines.append(f"MATRPO closes {share} of the random → centralized gap")
    return "\n".join(lines) + "\n"


def read_rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def plot(rows: Sequence[dict], out_png: Path, title: str) -> None:
    """Mean team return and 95% band per method against environment steps; random as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_methods(ax, rows, title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def plot_methods(ax: Any, rows: Sequence[dict], title: str, label_of: Any = None) -> None:
    """Draw on matplotlib axes `ax`: per method (or per `label_of(row)`) the mean team return
    over seeds with its 95% Student-t band against environment steps, each seed cut to the
    shortest; the random policy as a dashed line at its mean."""
    label_of = label_of or (lambda r: r["method"])
    for label in sorted({label_of(r) for r in rows}):
        mine = [r for r in rows if label_of(r) == label]
        seeds = sorted({int(r["seed"]) for r in mine})
        length = min(sum(1 for r in mine if int(r["seed"]) == s) for s in seeds)
        curves = np.array(
            [[float(r["team_return"]) for r in mine if int(r["seed"]) == s][:length] for s in seeds]
        )
        steps = np.array([int(r["env_steps"]) for r in mine if int(r["seed"]) == seeds[0]][:length])
        if mine[0]["method"] == Method.RANDOM:
            ax.axhline(curves.mean(), color="grey", linestyle="--", label="random policy")
            continue
        mean, half = confidence_band(curves)
        ax.plot(steps, mean, label=f"{label} ({len(seeds)} seeds)")
        ax.fill_between(steps, mean - half, mean + half, alpha=0.25)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("team return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()


RESUME_KEEPS = {"resume", "jobs", "log_level", "checkpoints"}
"""the options --resume may be given with (they do not change what a run computes)."""
STATUS_KEEPS = {"status", "log_level"}


def build_parser(only_given: bool = False) -> argparse.ArgumentParser:
    """The command line; `only_given`: every default suppressed, so that the parsed namespace
    holds only the options given (`given_options`)."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
        epilog="A sweep across sessions: start it with --out DIR; after a stop (Ctrl-C, a "
        "killed session) `--resume DIR` continues every unfinished run from its last "
        "iteration, and `--status DIR` shows what is left.",
    )

    def add(*names: str, **kwargs: Any) -> None:
        if only_given:
            kwargs["default"] = argparse.SUPPRESS
        p.add_argument(*names, **kwargs)

    add(
        "--methods",
        nargs="+",
        choices=[str(m) for m in TRAINED],
        default=list(MODES),
        help="methods to train (default: the three of the paper; team_advantage, one_region "
        "and agent_critics are diagnostic references that pool the agents' advantages, "
        "stepped on by independent agents with a trust region each, by them as one policy "
        "under one trust region, and by the centralized learner)",
    )
    add("--task", choices=[str(t) for t in TASKS], default=Task.NAVIGATION, help="which task")
    add(
        "--env",
        default=None,
        metavar="PACKAGE.MODULE:FACTORY",
        help="train on any PettingZoo ParallelEnv instead of --task (then --task, --agents, "
        "--hunters and --banks are unused), e.g. mpe2.simple_spread_v4:parallel_env "
        "(default: none: the task)",
    )
    add(
        "--env-kwargs",
        type=json_object,
        default=None,
        metavar="JSON",
        help="keyword arguments of the --env factory, a JSON object (default: {})",
    )
    d = RunConfig()
    add("--agents", type=int, default=d.n_agents, help="navigation: N")
    add("--hunters", type=int, default=d.hunters, help="treasure: hunters")
    add("--banks", type=int, default=d.banks, help="treasure: banks")
    add("--seeds", type=int, nargs="+", default=[0, 1, 2], help="run seeds")
    add("--iterations", type=int, default=500, help="policy iterations per run")
    add("--episodes", type=int, default=100, help="B episodes per iteration")
    add("--steps", type=int, default=100, help="T steps per episode")
    add(
        "--admm-activations",
        type=int,
        default=None,
        metavar="K",
        help="K: ADMM activations per policy iteration "
        + paper_table_help(1, UpdateConfig().admm_activations),
    )
    add(
        "--beta",
        type=float,
        default=None,
        help="ADMM penalty β " + paper_table_help(2, UpdateConfig().beta),
    )
    add(
        "--max-kl",
        type=float,
        default=None,
        help="δ/N: each agent's KL bound " + paper_table_help(0, UpdateConfig().max_kl),
    )
    add(
        "--cg-recycle",
        type=int,
        default=None,
        help="CG Krylov recycling: directions kept per iteration, 0 = off "
        f"(default: {UpdateConfig().cg_recycle})",
    )
    add(
        "--hidden",
        type=int,
        nargs="+",
        default=None,
        help="hidden layer widths (default: " + " ".join(map(str, NetworkConfig().hidden)) + ")",
    )
    add(
        "--set",
        action="append",
        default=None,
        metavar="SECTION.FIELD=VALUE",
        help="set a field of every run's RunConfig, after Table I and the flags above "
        "(repeatable): e.g. update.beta=3, critic.epochs=10, network.hidden=64,64, "
        "schedule=random; the value is parsed by the field's type (default: no overrides)",
    )
    # every run keeps its checkpoints now; the flag stays so that old commands.txt still run
    add("--checkpoints", action="store_true", help=argparse.SUPPRESS)
    add(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="runs trained at once, each in its own process with one torch thread "
        "(default: the number of cores, %(default)s here)",
    )
    add("--out", type=Path, help="directory of a new sweep (required unless --resume or --status)")
    add(
        "--resume",
        type=Path,
        metavar="DIR",
        help="continue the sweep in DIR as its manifest.json records it; only --jobs and "
        "--log-level may be given with it (default: start a new sweep in --out)",
    )
    add(
        "--status",
        type=Path,
        nargs="+",
        metavar="DIR",
        help="print the progress of the sweep in each DIR (e.g. results/fig2/*/*) and exit, "
        "starting nothing (default: off)",
    )
    add("--log-level", default="WARNING", help="python log level")
    return p


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def given_options(argv: Sequence[str]) -> set[str]:
    """The destinations of the options `argv` gives explicitly (whatever their value)."""
    return set(vars(build_parser(only_given=True).parse_args(argv)))


def configs(args: argparse.Namespace) -> list[tuple[str, RunConfig]]:
    """(method, RunConfig) of every run the arguments ask for. Raises OverrideError for a bad
    --set, and ValueError for repeated methods or seeds."""
    for name, values in (("methods", args.methods), ("seeds", args.seeds)):
        if len(set(values)) != len(values):
            raise ValueError(f"--{name} repeats a value: {' '.join(map(str, values))}")
    env = getattr(args, "env", None) or ""
    # with an env factory the task's fields are unused; env_options without env is refused
    base = RunConfig(
        task=args.task,
        n_agents=args.agents,
        hunters=args.hunters,
        banks=args.banks,
        env=env,
        env_options=getattr(args, "env_kwargs", None) or {},
        iterations=args.iterations,
        episodes=args.episodes,
        steps=args.steps,
    )
    if env:  # the agents and their spaces, read off one copy of the env, once for the sweep
        from env_server import with_env_spaces

        base = with_env_spaces(base)
    base = paper_update(base)
    overrides = {
        "admm_activations": args.admm_activations,
        "beta": args.beta,
        "max_kl": args.max_kl,
        "cg_recycle": args.cg_recycle,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if overrides:
        base = dataclasses.replace(base, update=dataclasses.replace(base.update, **overrides))
    if args.hidden:
        base = dataclasses.replace(
            base, network=dataclasses.replace(base.network, hidden=tuple(args.hidden))
        )
    assignments = args.set or []
    for text in assignments:
        name = text.partition("=")[0].strip()
        if name in ("mode", "seed"):
            flag = "--methods" if name == "mode" else "--seeds"
            raise OverrideError(f"{text!r}: every run's {name} is set by {flag}")
    base = with_overrides(base, assignments)
    return [
        (m, dataclasses.replace(base, mode=Method(m).mode, seed=s))
        for m in args.methods
        for s in args.seeds
    ]


def sweep_runs(args: argparse.Namespace) -> list[tuple[str, RunConfig]]:
    """Every run of a new sweep, in the order of returns.csv: the random policy per seed (on
    the first method's config), then method × seed."""
    runs = configs(args)
    by_seed: dict[int, RunConfig] = {}
    for _, cfg in runs:
        by_seed.setdefault(cfg.seed, cfg)
    return [(Method.RANDOM, by_seed[s]) for s in args.seeds] + runs


def this_session() -> Session:
    """This machine and the code as it is now: what a sweep records in each run it trains
    (taken once when the sweep starts, as its pool workers import the code then)."""
    return Session(machine(), code_version())


def code_version() -> str:
    """The commit this code runs from, "<sha> with local changes" when tracked files outside
    results/ differ from it, or the installed package's version outside a git checkout:
    commands.txt records it per session, so that every result can be traced to its code."""
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30, check=True
        ).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root:
            raise subprocess.SubprocessError("not this package's checkout")
        sha = git("rev-parse", "--short=12", "HEAD")
        changed = git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!results")
    except (OSError, subprocess.SubprocessError):
        try:
            return f"matrpo-bus {importlib.metadata.version('matrpo-bus')} (not a git checkout)"
        except importlib.metadata.PackageNotFoundError:
            return "unknown (not a git checkout, not installed)"
    return f"{sha} with local changes" if changed else sha


def sweep_rows(out: Path, manifest: dict[str, Any]) -> list[dict]:
    """The rows of every finished run of the sweep, in the manifest's order.

    A finished run's rows come from its folder's rows.jsonl, or, where the folder is not there,
    from the rows ``returns.csv`` already holds for it: a fresh clone of a committed sweep has
    the finished runs only in returns.csv (their folders are not committed) and the unfinished
    runs' folders. A finished run found in neither raises SweepError (nothing is dropped)."""
    recorded = recorded_rows(out)
    rows: list[dict] = []
    for entry in manifest["runs"]:
        if entry["status"] == RunStatus.DONE:
            run = RunDir(out / RUNS / entry["name"], sweep.run_config(entry), entry["method"])
            got = run.rows() or recorded.get((entry["method"], int(entry["seed"])), [])
            if not got:
                raise SweepError(
                    f"run {entry['name']} is done, but neither {run.rows_path} nor "
                    f"{out / 'returns.csv'} holds its rows"
                )
            rows += got
    return rows


def recorded_rows(out: Path) -> dict[tuple[str, int], list[dict]]:
    """The rows of ``<out>/returns.csv`` by (method, seed), numbers parsed back ({} if none)."""
    path = out / "returns.csv"
    if not path.exists():
        return {}
    by_run: dict[tuple[str, int], list[dict]] = {}
    with path.open(newline="") as f:
        for raw in csv.DictReader(f):
            row = {k: _number(v) if k not in ("method", "task") else v for k, v in raw.items()}
            by_run.setdefault((row["method"], int(row["seed"])), []).append(row)
    return by_run


def _number(text: str) -> int | float | str:
    """A CSV cell as the int or float it was written from ('' stays '')."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def write_returns(out: Path, rows: Sequence[dict]) -> None:
    """`<out>/returns.csv` with `rows`, atomically (never half a file, never a row twice)."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(out / "returns.csv", text.getvalue().encode(), mode=PUBLIC_FILE)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    given = given_options(argv)
    if args.status is not None and args.resume is not None:
        parser.error("--status and --resume: give one of them")
    if args.status is not None:
        if given - STATUS_KEEPS:
            parser.error(
                f"--status DIR takes no other arguments; given: {_flags(given - STATUS_KEEPS)}"
            )
        try:
            sys.stdout.write("\n".join(sweep.status(out) for out in args.status))
        except SweepError as err:
            parser.exit(ExitCode.FAILURE, f"matrpo-experiment: {err}\n")
        return ExitCode.OK
    command = "matrpo-experiment " + shlex.join(argv)
    if args.resume is not None:
        out = args.resume
        extra = given - RESUME_KEEPS - {"out"}
        if "out" in given and args.out.resolve() != out.resolve():
            extra.add("out")
        if extra:
            parser.error(
                f"--resume {out} continues the sweep exactly as {out / MANIFEST} records it, so "
                f"it takes no arguments that define runs; given: {_flags(extra)}. Only --jobs "
                "and --log-level may change; for other settings start a new sweep with --out."
            )
        try:
            manifest = sweep.load_manifest(out)
        except SweepError as err:
            parser.error(str(err))
        new = False
    else:
        if args.out is None:
            parser.error("--out DIR is required for a new sweep (or --resume DIR, --status DIR)")
        out = args.out
        try:
            runs = sweep_runs(args)
        except ValueError as err:
            parser.error(str(err))
        if (out / MANIFEST).exists():
            parser.error(
                f"{out} already holds a sweep ({out / MANIFEST}): continue it with "
                f"`matrpo-experiment --resume {out}`, see it with `--status {out}`, or choose "
                "another --out"
            )
        manifest = sweep.new_manifest(command, args.set or [], runs, machine())
        new = True
    try:
        return run_sweep(out, manifest, new, command, max(1, args.jobs), args.log_level.upper())
    except SweepError as err:
        log.error("%s", err)
        return ExitCode.FAILURE


def _flags(dests: set[str]) -> str:
    return ", ".join(sorted("--" + d.replace("_", "-") for d in dests))


def run_sweep(
    out: Path, manifest: dict[str, Any], new: bool, command: str, jobs: int, level: str
) -> int:
    """Train every run of the manifest that is not done, `jobs` at a time; returns the exit
    code (1 if a run failed; 128 + N when stopped by signal N, everything checkpointed)."""
    out.mkdir(parents=True, exist_ok=True)
    entries = manifest["runs"]
    run_dirs = [RunDir(out / RUNS / e["name"], sweep.run_config(e), e["method"]) for e in entries]
    session = this_session()  # recorded in commands.txt and in every run it trains
    with sweep.sweep_lock(out):
        sweep.remove_temporaries(out)
        sweep.remove_temporaries(out / sweep.POLICIES)
        if new:
            for run in run_dirs:
                run.reset()
            for kept in (out / sweep.POLICIES).glob("*.pt"):  # an older sweep's, given up
                kept.unlink()
            lines = [command]
            if manifest["overrides"]:
                lines.append("overrides: " + " ".join(manifest["overrides"]))
            lines += [f"machine: {session.machine}", f"code: {session.code}", ""]
            (out / "commands.txt").write_text("\n".join(lines))
        else:
            for run in run_dirs:
                run.check_config()
        for entry in entries:  # a run that failed before is trained again: pending, not failed
            if entry["status"] == RunStatus.FAILED:
                entry["status"] = RunStatus.PENDING
                entry.pop("error", None)
        pending = [i for i, e in enumerate(entries) if e["status"] != RunStatus.DONE]
        # a session records itself where it trains: a resume of a finished sweep (run.sh
        # passes every finished setting again each session) leaves commands.txt as it was
        recorded = new or bool(pending)
        if not pending:
            log.info("%s: every run is done; nothing to train", out)
        elif not new:
            with (out / "commands.txt").open("a") as f:
                f.write(f"resumed: {command}\nmachine: {session.machine}\ncode: {session.code}\n")
        manifest["jobs"] = jobs
        sweep.save_manifest(out, manifest)
        write_returns(out, sweep_rows(out, manifest))
        for entry, run in zip(entries, run_dirs, strict=True):
            if entry["status"] == RunStatus.DONE:  # runs finished before the sweep kept policies
                keep_final_policies(out, run)
        start, code = time.perf_counter(), ExitCode.OK
        restore = (
            on_stop_signals(exit_on_stop_signal)
            if threading.current_thread() is threading.main_thread()
            else {}
        )
        try:
            if pending:
                code = train_pending(out, manifest, run_dirs, pending, jobs, level, session)
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else ExitCode.FAILURE
            log.warning(
                "stopped; every finished iteration is checkpointed: continue with "
                "matrpo-experiment --resume %s",
                out,
            )
        finally:
            for signum, handler in restore.items():
                signal.signal(signum, handler)
            wall = time.perf_counter() - start
            if recorded:
                with (out / "commands.txt").open("a") as f:
                    stopped = "" if code == ExitCode.OK else f" (exit code {int(code)})"
                    f.write(f"wall time: {wall:.0f} s{stopped}\n")
        if all(e["status"] == RunStatus.DONE for e in entries):
            finish(out, manifest)
    return code


def train_pending(
    out: Path,
    manifest: dict[str, Any],
    run_dirs: list[RunDir],
    pending: list[int],
    jobs: int,
    level: str,
    session: Session,
) -> int:
    """Train the runs `pending` (indices into the manifest) in a pool of `jobs` processes,
    `session` recorded in each, recording each in the manifest and returns.csv as it
    finishes."""
    entries, failed = manifest["runs"], []
    load_training_code()  # this process keeps the final policies (matrpo.policies)
    work = [(i, entries[i]["method"], run_dirs[i].cfg, run_dirs[i].path, session) for i in pending]
    pool = ProcessPoolExecutor(
        max_workers=min(jobs, len(work)),
        mp_context=get_context("spawn"),
        initializer=_worker_init,
        initargs=(level,),
    )
    try:
        futures = [pool.submit(run_job, job) for job in work]
        for future in as_completed(futures):
            try:
                index, rows, error = future.result()
            except BrokenProcessPool as err:
                # a worker died without a word (SIGKILL, the out-of-memory killer) or could
                # not start: its run and the others cannot report; their checkpoints are kept
                unfinished = [e["name"] for e in entries if e["status"] != RunStatus.DONE]
                cause = f": {err.__cause__}" if err.__cause__ is not None else ""
                log.error(
                    "a worker process ended without reporting (%s%s: killed? out of memory? "
                    "failed to start?); the other workers were stopped too; not finished: %s; "
                    "every finished iteration is checkpointed: continue with "
                    "matrpo-experiment --resume %s",
                    err,
                    cause,
                    ", ".join(unfinished),
                    out,
                )
                return ExitCode.FAILURE
            entry = entries[index]
            if rows is None:
                entry.update(status=RunStatus.FAILED, error=error)
                failed.append(entry["name"])
                log.error("failed: %s: %s", entry["name"], error)
            else:
                entry.pop("error", None)
                entry.update(
                    status=RunStatus.DONE,
                    final_team_return=rows[-1]["team_return"],
                    sessions=run_dirs[index].sessions(),
                )
            sweep.save_manifest(out, manifest)
            write_returns(out, sweep_rows(out, manifest))
            if rows is not None:  # the sweep's progress on stdout, whatever the log level
                with contextlib.suppress(OSError):  # a closed terminal must not stop the sweep
                    sys.stdout.write(
                        f"matrpo-experiment: done: {entry['method']} seed {entry['seed']}, "
                        f"final team return {rows[-1]['team_return']:.2f}\n"
                    )
                    sys.stdout.flush()
                keep_final_policies(out, run_dirs[index])
    except BaseException:
        with stop_signals_ignored():  # a second Ctrl-C must not skip the workers' stop
            stop_workers(pool)
            pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if failed:
        log.error("%d run(s) failed: %s; rerun them with --resume %s", len(failed), failed, out)
        return ExitCode.FAILURE
    return ExitCode.OK


@contextlib.contextmanager
def stop_signals_ignored() -> Iterator[None]:
    """SIGINT and SIGTERM ignored inside the block (in the main thread; elsewhere as they are)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def stop_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM to every worker of `pool` (a stop signal or an error in the sweep process): a
    worker stops at once, and its run keeps its last finished iteration. The executor has no
    public way to do this before Python 3.14's terminate_workers."""
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(OSError, ValueError):  # gone already
            process.terminate()


def keep_final_policies(out: Path, run: RunDir) -> None:
    """Write the finished run's policies to `<out>/policies/` (`matrpo.policies`) unless they
    are there, or it has none (the random policy), or its folder is not on this machine (a
    clone of a committed sweep). A failure is logged, not raised: the run's rows are its
    result, and are kept either way."""
    path = sweep.policy_file(out, run.path.name)
    if run.method == Method.RANDOM or path.exists() or not run.path.is_dir():
        return
    from matrpo.policies import export_final_policies  # torch: not for --status

    try:
        export_final_policies(run, path)
    except (SweepError, OSError, ValueError) as err:
        log.warning("the final policies of %s are not kept: %s", run.path.name, err)


def finish(out: Path, manifest: dict[str, Any]) -> None:
    """The plot and the summary of a complete sweep."""
    rows = sweep_rows(out, manifest)
    cfg = sweep.run_config(manifest["runs"][0])
    title = f"{cfg.env_name} N={cfg.agents}, {cfg.episodes}×{cfg.steps} steps per iteration"
    plot(rows, out / "learning_curves.png", title)
    text_rows = [{k: str(v) for k, v in r.items()} for r in rows]
    (out / "summary.txt").write_text(summary(text_rows))


if __name__ == "__main__":
    sys.exit(main())
