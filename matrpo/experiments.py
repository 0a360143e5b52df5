"""Method × task × seed experiments: team return per iteration to CSV, plotted with 95% bands.

`matrpo-experiment --methods matrpo independent centralized --task navigation --agents 3
--seeds 0 1 2 --iterations 100 --out results/nav3` trains every combination through the
in-process path (which the equivalence tests prove identical to the multi-process run), a
uniform-random policy as the reference line, and writes

    <out>/returns.csv       method,task,n_agents,seed,iteration,env_steps,team_return,wall_s
    <out>/commands.txt      the exact command line and the machine
    <out>/learning_curves.png  mean and 95% confidence band per method (Student t over seeds)
    <out>/summary.txt       final returns per method and the gap MATRPO closes
    <out>/runs/<method>_seed<s>/  with --checkpoints: config.json and each learner's checkpoint,
                            the layout of a `matrpo-run` directory (so `matrpo-render` plays it)

The CSV also carries, per iteration and averaged over the learners, `admm_residual` (the
consensus residual at each agent's last ADMM activation, MATRPO only) and `kl` (the exact KL of
the update), the diagnostics that explain a gap between MATRPO and centralized TRPO.

Hyperparameters default to the paper's Table I for the task and size (`paper_update`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from run_contract.cli import DefaultsHelpFormatter
from run_contract.config import MODES, TASKS, RunConfig, paper_table_help, paper_update
from run_contract.hyperparameters import NetworkConfig, UpdateConfig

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
]
CONFIDENCE = 0.95
#: diagnostic references, trained like a method but not decentralized: method -> RunConfig mode
#: ('team_advantage': independent-TRPO agents all stepping on Σ_q Â^q, what MATRPO's consensus
#: converges to; `agent_node.inprocess.update_with_team_advantage`)
REFERENCES = {"team_advantage": "independent"}
METHODS = (*MODES, *REFERENCES)


def mean_metric(metrics: Sequence[dict[str, float]], name: str) -> float | str:
    """The mean of metric `name` over the learners that logged it ('' when none did)."""
    values = [m[name] for m in metrics if name in m]
    return float(np.mean(values)) if values else ""


def run_one(method: str, cfg: RunConfig, save_dir: Path | None = None) -> list[dict]:
    """Train one (method, seed) in this process; the rows of its learning curve. With
    `save_dir`, leave the run's config and every learner's checkpoint there."""
    import torch

    from agent_node import inprocess

    if cfg.mode != REFERENCES.get(method, method):
        raise ValueError(f"method {method!r} does not run with mode {cfg.mode!r}")
    update = (
        inprocess.update_with_team_advantage
        if method == "team_advantage"
        else inprocess.update_agents
    )

    torch.set_num_threads(cfg.torch_threads)
    rows: list[dict] = []

    def on_iteration(r: IterationResult) -> None:
        rows.append(
            row(
                cfg,
                method,
                r.iteration,
                r.env_steps,
                r.team_return,
                r.wall_s,
                mean_metric(r.agent_metrics, "admm/residual_last"),
                mean_metric(r.agent_metrics, "trpo/kl"),
            )
        )

    agents = inprocess.train_inprocess(cfg, on_iteration, update=update)
    if save_dir is not None:
        save_dir.mkdir(parents=True, exist_ok=True)
        cfg.save(save_dir / "config.json")
        for agent in agents:
            agent.save_checkpoint(save_dir / cfg.learner_name(agent.q) / "checkpoint.pt")
    return rows


def run_saved(job: tuple[str, RunConfig, Path | None]) -> list[dict]:
    """`run_one` for a process pool (one picklable argument)."""
    return run_one(*job)


def run_random(cfg: RunConfig) -> list[dict]:
    """The uniform-random joint policy's team return, one row per iteration's episodes."""
    from env_server import BatchedEnv

    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, backend=cfg.env_backend, **cfg.env_kwargs())
    rng = np.random.default_rng(cfg.seed)
    rows, start = [], time.perf_counter()
    for k in range(cfg.iterations):
        env.reset(seed=cfg.reset_seed(k))
        totals = np.zeros(cfg.episodes)
        for _ in range(cfg.steps):
            actions = rng.integers(0, 5, size=(cfg.episodes, env.n_agents))
            totals += env.step(actions).rewards.sum(1)
        rows.append(
            row(
                cfg,
                "random",
                k,
                cfg.samples * (k + 1),
                float(totals.mean()),
                time.perf_counter() - start,
            )
        )
    env.close()
    return rows


def row(
    cfg: RunConfig,
    method: str,
    iteration: int,
    env_steps: int,
    team_return: float,
    wall_s: float,
    admm_residual: float | str = "",
    kl: float | str = "",
) -> dict:
    return {
        "method": method,
        "task": cfg.task,
        "n_agents": cfg.agents,
        "seed": cfg.seed,
        "iteration": iteration,
        "env_steps": env_steps,
        "team_return": team_return,
        "wall_s": round(wall_s, 3),
        "admm_residual": admm_residual,
        "kl": kl,
    }


def student_t_quantile(p: float, dof: int) -> float:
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
    if {"random", "centralized", "matrpo"} <= set(final):
        rnd, cen, mat = (final[m][0] for m in ("random", "centralized", "matrpo"))
        lines.append(
            f"MATRPO closes {(mat - rnd) / (cen - rnd):.1%} of the random → centralized gap"
        )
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
    methods = sorted({r["method"] for r in rows})
    for method in methods:
        mine = [r for r in rows if r["method"] == method]
        seeds = sorted({int(r["seed"]) for r in mine})
        length = min(sum(1 for r in mine if int(r["seed"]) == s) for s in seeds)
        curves = np.array(
            [[float(r["team_return"]) for r in mine if int(r["seed"]) == s][:length] for s in seeds]
        )
        steps = np.array([int(r["env_steps"]) for r in mine if int(r["seed"]) == seeds[0]][:length])
        if method == "random":
            ax.axhline(curves.mean(), color="grey", linestyle="--", label="random policy")
            continue
        mean, half = confidence_band(curves)
        ax.plot(steps, mean, label=f"{method} ({len(seeds)} seeds)")
        ax.fill_between(steps, mean - half, mean + half, alpha=0.25)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("team return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    p.add_argument(
        "--methods",
        nargs="+",
        choices=METHODS,
        default=list(MODES),
        help="methods to train (default: the three of the paper; team_advantage is a "
        "diagnostic reference that pools the agents' advantages)",
    )
    p.add_argument("--task", choices=TASKS, default="navigation", help="which task")
    p.add_argument("--agents", type=int, default=3, help="navigation: N")
    p.add_argument("--hunters", type=int, default=6, help="treasure: hunters")
    p.add_argument("--banks", type=int, default=2, help="treasure: banks")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="run seeds")
    p.add_argument("--iterations", type=int, default=500, help="policy iterations per run")
    p.add_argument("--episodes", type=int, default=100, help="B episodes per iteration")
    p.add_argument("--steps", type=int, default=100, help="T steps per episode")
    p.add_argument(
        "--admm-activations",
        type=int,
        default=None,
        metavar="K",
        help="K: ADMM activations per policy iteration "
        + paper_table_help(1, UpdateConfig().admm_activations),
    )
    p.add_argument(
        "--beta",
        type=float,
        default=None,
        help="ADMM penalty β " + paper_table_help(2, UpdateConfig().beta),
    )
    p.add_argument(
        "--max-kl",
        type=float,
        default=None,
        help="δ/N: each agent's KL bound " + paper_table_help(0, UpdateConfig().max_kl),
    )
    p.add_argument(
        "--cg-recycle",
        type=int,
        default=None,
        help="CG Krylov recycling: directions kept per iteration, 0 = off "
        f"(default: {UpdateConfig().cg_recycle})",
    )
    p.add_argument(
        "--hidden",
        type=int,
        nargs="+",
        default=None,
        help="hidden layer widths (default: " + " ".join(map(str, NetworkConfig().hidden)) + ")",
    )
    p.add_argument(
        "--checkpoints",
        action="store_true",
        help="keep every run's config and final checkpoints in <out>/runs/ (for matrpo-render)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="runs trained at once (one process each)",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--log-level", default="WARNING", help="python log level")
    return p.parse_args(argv)


def configs(args: argparse.Namespace) -> list[tuple[str, RunConfig]]:
    """(method, RunConfig) of every run the arguments ask for."""
    base = RunConfig(
        task=args.task,
        n_agents=args.agents,
        hunters=args.hunters,
        banks=args.banks,
        iterations=args.iterations,
        episodes=args.episodes,
        steps=args.steps,
    )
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
        base = dataclasses.replace(base, network=NetworkConfig(hidden=tuple(args.hidden)))
    return [
        (m, dataclasses.replace(base, mode=REFERENCES.get(m, m), seed=s))
        for m in args.methods
        for s in args.seeds
    ]


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    runs = configs(args)
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}"
    )
    (args.out / "commands.txt").write_text(
        "matrpo-experiment "
        + shlex.join(sys.argv[1:] if argv is None else list(argv))
        + f"\nmachine: {machine}\n"
    )
    start = time.perf_counter()
    rows: list[dict] = []
    for s in args.seeds:
        rows += run_random(dataclasses.replace(runs[0][1], seed=s))
    with ProcessPoolExecutor(
        max_workers=max(1, args.jobs), mp_context=get_context("spawn")
    ) as pool:
        jobs = [
            (m, cfg, args.out / "runs" / f"{m}_seed{cfg.seed}" if args.checkpoints else None)
            for m, cfg in runs
        ]
        for (method, cfg), result in zip(runs, pool.map(run_saved, jobs), strict=True):
            rows += result
            log.warning(
                "done: %s seed %d, final team return %.2f",
                method,
                cfg.seed,
                result[-1]["team_return"],
            )
    with (args.out / "returns.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    title = f"{args.task} N={runs[0][1].agents}, {args.episodes}×{args.steps} steps per iteration"
    plot(rows, args.out / "learning_curves.png", title)
    text_rows = [{k: str(v) for k, v in r.items()} for r in rows]
    (args.out / "summary.txt").write_text(summary(text_rows))
    with (args.out / "commands.txt").open("a") as f:
        f.write(f"wall time: {time.perf_counter() - start:.0f} s\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
