"""Speed of the policy update and of the bus, measured side by side in one run (issues 6, 14).

Prints, as markdown tables:
1. ms per primal step (one agent's update in one round, whatever its number of links) ÷ one
   full-batch VJP, for the new default ADMM step (jacobi rounds), today's paper-faithful
   step (cyclic rounds) and single-change variants of the new one (nav N=3, Table I's K as
   the cap, M = B·T samples of a real rollout, one thread);
2. rollout throughput over the bus ÷ in-process rollout (same envs, policies and seeds);
3. payload bytes per link activation ÷ (N·M·4);
4. one policy iteration's wall time over the real processes (matrpo-run) for navigation N=3
   and 6 and treasure 6+2 (paper sizes), split into rollout, critic, ADMM compute, waiting
   and the rest of the update, with the primal steps per iteration;
5. how one agent's per-iteration ADMM cost grows with N and M.

Every configuration is spelled out below (NEW_DEFAULT, TODAY), not taken from RunConfig's
defaults, so the script measures the same things before and after the defaults change.

    .venv/bin/python benchmarks/bench_admm.py            # everything (about 15 minutes idle)
    .venv/bin/python benchmarks/bench_admm.py --quick    # small sizes (about 2 minutes)
    .venv/bin/python benchmarks/bench_admm.py --parts 4 --configs new --cases nav3  # 3 s target
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agent_node import inprocess
from agent_node.learner import ActivationStats, MatrpoLearner
from agent_node.log_ratio import make_weighted_jacobian_transpose
from agent_node.policy import FactoredPolicy, flat_params
from agent_node.steps import make_learners, run_obs_dims
from bus import LinkMsg
from env_server import BatchedEnv
from run_contract.config import RunConfig, with_overrides
from run_contract.hyperparameters import UpdateConfig
from run_contract.plumbing import machine
from topology import incident_edges, ring, rounds_of, schedule

Spec = dict[str, Any]
"""a configuration as ``SECTION.FIELD: value`` (``matrpo-run --set`` names)."""

PINNED: Spec = {"critic.history": "none", "network.policy_history": "none"}
"""fields both configurations share, pinned in case their defaults change too."""

NEW_DEFAULT: Spec = {
    **PINNED,
    "schedule": "jacobi",
    "update.primal": "gauss_newton",
    "update.other_heads": "copies",
    "update.guard": False,
    "update.final_line_search": True,
    "update.cg_recycle": 40,
    "update.primal_cg_iters": 1,
    "update.link_values": "linear",
    "update.admm_tol": 0.05,
    "update.admm_patience": 5,
}
"""the default since issue 14 (results/admm_variants: `gn_copies_jacobi_b1_stop`), spelled out;
δ/N, K (the cap on the rounds) and β are Table I's, as for today's."""

TODAY: Spec = {
    **PINNED,
    "schedule": "cyclic",
    "update.primal": "fisher",
    "update.other_heads": "network",
    "update.guard": True,
    "update.guard_merit": True,
    "update.final_line_search": False,
    "update.cg_recycle": 0,
    "update.primal_cg_iters": 10,
    "update.link_values": "exact",
    "update.admm_tol": 0.0,
    "update.admm_patience": 0,
    "update.guard_keeps_previous": True,
}
"""today's paper-faithful default; β is Table I's for the task (PAPER)."""

CONFIGS: dict[str, Spec] = {"new": NEW_DEFAULT, "today": TODAY}
"""what --configs chooses from (parts 4 and 5; part 2 runs the new default)."""

VARIANTS: dict[str, Spec] = {
    "new default": NEW_DEFAULT,
    "today (paper-faithful)": TODAY,
    "new, no recycling": {**NEW_DEFAULT, "update.cg_recycle": 0},
    "new, exact link values": {**NEW_DEFAULT, "update.link_values": "exact"},
    "new, 2 CG iterations, exact link values": {
        **NEW_DEFAULT,
        "update.primal_cg_iters": 2,
        "update.link_values": "exact",
    },
    "new, 10 CG iterations, exact link values (until session 6)": {
        **NEW_DEFAULT,
        "update.primal_cg_iters": 10,
        "update.link_values": "exact",
    },
    "new, primal fisher": {**NEW_DEFAULT, "update.primal": "fisher"},
    "new, other_heads network": {**NEW_DEFAULT, "update.other_heads": "network"},
    "new, final line search off": {**NEW_DEFAULT, "update.final_line_search": False},
    "new, exact primal": {**NEW_DEFAULT, "update.primal": "exact"},
}
"""part 1: the two configurations and single changes of the new one."""

PAPER: dict[str, tuple[list[str], float, int, float]] = {
    # name: (matrpo-run task flags, δ/N, K, β) -- the paper's Table I, spelled out
    "navigation N=3": (["--task", "navigation", "--agents", "3"], 0.003, 100, 1.0),
    "navigation N=6": (["--task", "navigation", "--agents", "6"], 0.003, 150, 1.0),
    "treasure 6+2": (
        ["--task", "treasure", "--hunters", "6", "--banks", "2"],
        0.001,
        200,
        5.0,
    ),
}
CASES = {"nav3": "navigation N=3", "nav6": "navigation N=6", "treasure": "treasure 6+2"}
"""what --cases chooses from (part 4)."""


def set_flags(spec: Spec) -> list[str]:
    """``matrpo-run --set`` flags for `spec`."""
    out: list[str] = []
    for name, value in spec.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        out += ["--set", f"{name}={text}"]
    return out


def size_flags(episodes: int, iterations: int) -> list[str]:
    """matrpo-run flags for B = `episodes` episodes of T = 100 steps, `iterations` iterations."""
    return ["--episodes", str(episodes), "--steps", "100", "--iterations", str(iterations)]


def paper_flags(case: str, activations: int | None = None) -> list[str]:
    """matrpo-run flags of a paper case: the task, and Table I's δ/N, K (or `activations`)
    and β, given explicitly."""
    flags, max_kl, k, beta = PAPER[case]
    k = k if activations is None else activations
    return [*flags, "--max-kl", str(max_kl), "--admm-activations", str(k), "--beta", str(beta)]


def configured(cfg: RunConfig, spec: Spec) -> RunConfig:
    """`cfg` with `spec` applied exactly as ``matrpo-run --set`` applies it."""
    return with_overrides(cfg, set_flags(spec)[1::2])


def paper_config(case: str, spec: Spec, **fields: Any) -> RunConfig:
    """The RunConfig of a paper case with `spec` on top (what part 4's launcher flags give)."""
    flags, max_kl, k, beta = PAPER[case]
    args = dict(zip(flags[::2], flags[1::2], strict=True))
    task = {"task": args["--task"]}
    if "--agents" in args:
        task["n_agents"] = int(args["--agents"])
    if "--hunters" in args:
        task |= {"hunters": int(args["--hunters"]), "banks": int(args["--banks"])}
    base = RunConfig(
        **task, **fields, update=UpdateConfig(max_kl=max_kl, admm_activations=k, beta=beta)
    )
    return configured(base, spec)


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Print an aligned markdown table (floats with 2 decimals unless already text)."""
    cells = [[f"{c:.2f}" if isinstance(c, float) else str(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[k]) for r in cells)) for k, h in enumerate(headers)]

    def line(items: Sequence[str]) -> str:
        return (
            "| "
            + " | ".join(
                s.ljust(w) if k == 0 else s.rjust(w)
                for k, (s, w) in enumerate(zip(items, widths, strict=True))
            )
            + " |"
        )

    print(line(headers))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in cells:
        print(line(row))
    sys.stdout.flush()


def timed(fn, repeat: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def network_vjp(policy: FactoredPolicy, theta: torch.Tensor, obs: torch.Tensor, actions):
    """w (N, M) ↦ (1/M) Σₙ Jⁿᵀwⁿ by one backward pass through the network at θ_old: the unit
    of the ÷ VJP columns (`make_weighted_jacobian_transpose`, the closed form of autograd's
    VJP, which the first ADMM step used for V; the step now gets V and Jx from per-layer
    scores stored once per iteration, `ScoreJacobian`, a product that costs about half)."""
    return make_weighted_jacobian_transpose(policy, theta, obs, actions)[1]


def prepared_agents(cfg: RunConfig) -> list:
    """Agents after one real rollout, with scaled advantages (ready for ADMM)."""
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    agents = make_learners(cfg)
    inprocess.rollout(cfg, env, agents, 0)
    inprocess.scale_advantages(cfg, agents)
    return agents


def primal_step_stats(rounds: list[list[ActivationStats]]) -> list[ActivationStats]:
    """One ActivationStats per primal step: `run_admm` returns, per round, both endpoints'
    stats of every live link (first end, then second), and an agent's links in a round share
    its one primal step."""
    steps: dict[tuple[int, int], ActivationStats] = {}
    for k, stats in enumerate(rounds):
        for idx, s in enumerate(stats):
            steps.setdefault((k, s.edge[idx % 2]), s)
    return list(steps.values())


def last_residuals(rounds: list[list[ActivationStats]]) -> list[float]:
    """Every link's residual at its last activation (the same at both ends)."""
    last: dict[tuple[int, int], float] = {}
    for stats in rounds:
        for s in stats:
            last[s.edge] = s.residual
    return list(last.values())


def activation_ratios(
    episodes: int, activations: int | None = None, case: str = "navigation N=3"
) -> None:
    k = PAPER[case][2] if activations is None else activations
    print(
        f"\n1. ms per primal step (one agent, one round, all its links) ÷ one full-batch VJP "
        f"({case}, M={episodes * 100}, K={k} rounds at most; target ≤ 2.5 for the new "
        "default)"
    )
    base = paper_config(case, PINNED, episodes=episodes, steps=100)
    base = dataclasses.replace(base, update=dataclasses.replace(base.update, admm_activations=k))
    agents = prepared_agents(base)
    graph = ring(base.agents)
    a0 = agents[0]
    b = a0._batch
    jt = network_vjp(a0.policy, a0.theta, b["obs"], b["actions"])
    w = torch.randn(base.agents, b["obs"].shape[0])

    def vjp_ms() -> float:
        """One VJP, the median of 7, timed right before each configuration (the machine's
        speed drifts: a ratio is only fair against a VJP measured at the same time)."""
        jt(w)
        return 1e3 * statistics.median(timed(lambda: jt(w), 1) for _ in range(7))

    def warm_up() -> None:
        """One untimed ADMM phase of the first configuration: the first timed row of a run
        was slower than the same configuration later (allocations, first products)."""
        cfg = configured(base, next(iter(VARIANTS.values())))
        learners = {a.q: a.learner(incident_edges(graph, a.q), cfg.update) for a in agents}
        inprocess.run_admm(learners, schedule(graph, cfg.schedule, 10, cfg.seed, 0))

    warm_up()
    rows = []
    for name, spec in VARIANTS.items():
        before = vjp_ms()
        cfg = configured(base, spec)
        upd = cfg.update
        learners = {a.q: a.learner(incident_edges(graph, a.q), upd) for a in agents}
        rounds = schedule(graph, cfg.schedule, upd.admm_activations, cfg.seed, 0)
        start = time.perf_counter()
        stats = inprocess.run_admm(learners, rounds)
        admm_s = time.perf_counter() - start
        vjp = 0.5 * (before + vjp_ms())  # the machine's speed drifts: before and after
        start = time.perf_counter()
        final = {q: lr.finalize() for q, lr in learners.items()}
        final_s = time.perf_counter() - start
        n_steps = sum(lr.primal_steps for lr in learners.values())
        per = admm_s / n_steps
        steps = primal_step_stats(stats)
        kl = max(lr.acting_kl(final[q]) for q, lr in learners.items()) / upd.max_kl
        rows.append(
            [
                f"{name} ({cfg.schedule})",
                f"{per * 1e3:.1f}",
                f"{vjp:.1f}",
                per * 1e3 / vjp,
                statistics.mean(s.cg_iterations for s in steps),
                statistics.mean(s.solves for s in steps),
                f"{statistics.mean(last_residuals(stats)):.3f}",
                kl,
                f"{n_steps / len(learners):.1f}",
                f"{final_s * 1e3 / len(learners):.1f}",
            ]
        )
    table(
        [
            "configuration (schedule)",
            "ms/primal step",
            "VJP ms",
            "÷ VJP",
            "CG its/solve",
            "solves/step",
            "end residual",
            "acting KL/(δ/N)",
            "primal steps/agent",
            "finalize ms/agent",
        ],
        rows,
    )
    print(
        "CG its/solve: of the step's last solve ('exact' solves several per step); end "
        "residual: mean over links of the last symmetric link residual; acting KL: the max "
        "over agents after finalize (the final line search where on); finalize is not in "
        "ms/primal step."
    )


def run_launcher(run_dir: Path, args: list[str]) -> None:
    cmd = [
        sys.executable,
        "-m",
        "matrpo.launcher",
        "--run-dir",
        str(run_dir),
        "--no-progress",
        *args,
    ]
    subprocess.run(
        cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=3600
    )


def read_metrics(run_dir: Path, n: int) -> list[list[dict]]:
    return [
        [json.loads(x) for x in (run_dir / f"agent_{q}" / "metrics.jsonl").open()] for q in range(n)
    ]


def rollout_ratio(episodes: int, tmp: Path, chunks: tuple[int, ...] = (1, 2, 4)) -> None:
    print(
        f"\n2. rollout throughput over the bus ÷ in-process (nav N=3, B={episodes}, T=100; "
        "C = rollout chunks pipelined over the bus; new default config, K=3)"
    )
    iterations = 4
    bus_s: dict[int, float] = {}
    for c in chunks:
        run_dir = tmp / f"rollout-{c}"
        run_launcher(
            run_dir,
            [
                *paper_flags("navigation N=3", activations=3),
                *set_flags(NEW_DEFAULT),
                *size_flags(episodes, iterations),
                "--seed",
                "1",
                "--rollout-chunks",
                str(c),
            ],
        )
        metrics = read_metrics(run_dir, 3)
        # iteration 0 includes start-up. Per iteration the agent that finished its update
        # last has the shortest rollout time: the others' includes waiting for it to act at
        # step 0, which is update skew, not rollout.
        bus_s[c] = statistics.median(
            min(m[k]["time/rollout_s"] for m in metrics) for k in range(1, iterations)
        )
    cfg = RunConfig.load(tmp / f"rollout-{chunks[0]}" / "config.json")
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    agents = make_learners(cfg)
    inproc = []
    for k in range(iterations):
        start = time.perf_counter()
        inprocess.rollout(cfg, env, agents, k)
        inproc.append(time.perf_counter() - start)
        for a in agents:
            a.end_iteration()
    in_s = statistics.median(inproc[1:])
    steps = cfg.episodes * cfg.steps
    rows = [["in-process, one batch", f"{steps / in_s:,.0f}", 1.0]]
    rows += [[f"over the bus, C = {c}", f"{steps / s:,.0f}", in_s / s] for c, s in bus_s.items()]
    table(["", "env steps/s", "÷ in-process (target ≥ 0.9)"], rows)


def wire_ratio() -> None:
    print("\n3. payload bytes per link activation ÷ (N·M·4) (only r travels; y is identical)")
    rows = []
    for n, m in ((3, 10_000), (6, 10_000), (8, 10_000)):
        payload = LinkMsg(0, 0, 0, (0, 1), np.zeros((n, m), np.float32)).encode()
        rows.append([f"N={n}, M={m:,}", f"{len(payload):,}", f"{len(payload) / (n * m * 4):.5f}"])
    table(["size", "bytes", "ratio"], rows)


def iteration_breakdown(
    tmp: Path,
    configs: Sequence[str],
    cases: Sequence[str],
    episodes: int = 100,
    iterations: int = 3,
) -> None:
    print(
        f"\n4. one policy iteration over the real processes (matrpo-run, B={episodes}, T=100, "
        f"Table I's δ/N and K; {iterations} iterations), seconds: mean over iterations "
        f"1..{iterations - 1} (0 includes start-up) and over agents; target nav N=3 ≤ 3 s "
        "with the new default"
    )
    rows = []
    for config in configs:
        for case in cases:
            run_dir = tmp / f"iter-{config}-{case.replace(' ', '-').replace('=', '')}"
            name = f"{case} (K={PAPER[case][2]}), {config}"
            try:
                run_launcher(
                    run_dir,
                    [
                        *paper_flags(case),
                        *set_flags(CONFIGS[config]),
                        *size_flags(episodes, iterations),
                    ],
                )
            except subprocess.CalledProcessError as err:
                rows.append([name, f"failed (exit {err.returncode}), logs in {run_dir}/logs"])
                continue
            cfg = RunConfig.load(run_dir / "config.json")
            metrics = read_metrics(run_dir, cfg.agents)
            later = [m[k] for m in metrics for k in range(1, iterations)]
            returns = [json.loads(x) for x in (run_dir / "env_server" / "returns.jsonl").open()]
            wall = statistics.mean(
                returns[k]["wall_s"] - returns[k - 1]["wall_s"] for k in range(1, iterations)
            )

            def mean(key: str, ms: list[dict] = later) -> float:
                return statistics.mean(m.get(key, 0.0) for m in ms)

            phases = ("time/critic_s", "time/admm_compute_s", "time/admm_wait_s")
            rest = mean("time/update_s") - sum(mean(k) for k in phases)
            vjp_s = backward_pass_s(cfg, 0)
            rows.append(
                [
                    name,
                    mean("time/rollout_s"),
                    *(mean(k) for k in phases),
                    rest,
                    wall,
                    f"{mean('admm/primal_steps'):.1f}",
                    mean("trpo/acting_kl") / cfg.update.max_kl,
                    f"{mean('admm/residual_last'):.3f}",
                    f"{vjp_s * 1e3:.1f}",
                    f"{wall / vjp_s:.0f}",
                ]
            )
    table(
        [
            "task, config",
            "rollout",
            "critic",
            "ADMM compute",
            "ADMM wait",
            "rest of update",
            "iteration",
            "primal steps/agent",
            "acting KL/(δ/N)",
            "end residual",
            "VJP ms",
            "iteration ÷ VJP",
        ],
        rows,
    )
    print(
        "rest of update: time/update_s minus critic and ADMM (the advantage scale's ring, "
        "building the learner, the final line search); iteration: between the env server's "
        "returns.jsonl lines; end residual: admm/residual_last; VJP: one backward pass of "
        "agent 0's network on the run's M samples (network_vjp, median of 7), timed right "
        "after the run."
    )


def backward_pass_s(cfg: RunConfig, q: int) -> float:
    """Seconds of one full-batch backward pass (`network_vjp`) of agent q's policy network
    on M = B·T samples of its observation size: the unit a run's iteration is compared to."""
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    m = cfg.episodes * cfg.steps
    policy = FactoredPolicy(run_obs_dims(cfg)[q], cfg.agents, 5, cfg.network.hidden)
    obs = torch.randn(m, run_obs_dims(cfg)[q], generator=gen)
    actions = torch.randint(0, 5, (m, cfg.agents), generator=gen)
    jt = network_vjp(policy, flat_params(policy), obs, actions)
    w = torch.randn(cfg.agents, m, generator=gen)
    jt(w)
    return statistics.median(timed(lambda: jt(w), 1) for _ in range(7))


def scaling(
    sizes_m: list[int], sizes_n: list[int], configs: Sequence[str], activations: int = 100
) -> None:
    print(
        f"\n5. one agent's ADMM cost per iteration (ring, K={activations}, synthetic samples, "
        "2 hidden layers of 128; the neighbours' r faked as −0.9·r)"
    )
    rows = []
    for config in configs:
        cfg = paper_config("navigation N=3", CONFIGS[config])
        upd = cfg.update
        for n in sizes_n:
            graph = ring(n)
            mine = rounds_of(schedule(graph, cfg.schedule, activations, cfg.seed, 0), 0)
            links = mine[0][1]
            stops = upd.admm_tol > 0 or upd.admm_patience > 0
            for m in sizes_m:
                gen = torch.Generator().manual_seed(0)
                torch.manual_seed(0)
                policy = FactoredPolicy(4 * n + 2, n, 5)
                obs = torch.randn(m, 4 * n + 2, generator=gen)
                actions = torch.randint(0, 5, (m, n), generator=gen)
                adv = torch.randn(m, generator=gen)
                theta = flat_params(policy)
                jt = network_vjp(policy, theta, obs, actions)
                vjp_s = timed(lambda jt=jt, m=m, n=n: jt(torch.ones(n, m)), 3)
                learner = MatrpoLearner(
                    0, policy, theta, obs, actions, adv, incident_edges(graph, 0), upd
                )

                def one(learner=learner, links=links):
                    sent = learner.step(links)
                    for edge in links:
                        learner.complete(edge, -0.9 * sent[edge])

                per = timed(one, 5)
                share = len(mine)
                rows.append(
                    [
                        f"{config} ({cfg.schedule})",
                        n,
                        f"{m:,}",
                        len(links),
                        f"{per * 1e3:.1f}",
                        per / vjp_s,
                        f"{'≤ ' if stops else ''}{share}",
                        f"{'≤ ' if stops else ''}{per * share:.2f}",
                    ]
                )
    table(
        [
            "config (schedule)",
            "N",
            "M",
            "links/step",
            "ms/primal step",
            "÷ VJP",
            "primal steps/agent",
            "ADMM s/iteration",
        ],
        rows,
    )
    print("≤: links stop early (admm_tol, admm_patience); K caps the rounds.")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help="small sizes; part 4 only nav N=3 with B=20",
    )
    p.add_argument(
        "--parts",
        type=int,
        nargs="+",
        default=[1, 2, 3, 4, 5],
        help="which parts to run (default all)",
    )
    p.add_argument(
        "--configs",
        default="new,today",
        help=f"parts 4 and 5: comma-separated of {', '.join(CONFIGS)} (default: new,today)",
    )
    p.add_argument(
        "--cases",
        default=",".join(CASES),
        help=f"part 4: comma-separated of {', '.join(CASES)} (default: all; --quick: nav3)",
    )
    p.add_argument(
        "--iterations",
        type=int,
        default=3,
        help="part 4: policy iterations per run, the first not counted (default 3)",
    )
    p.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="keep the runs' directories here (default: a temporary directory)",
    )
    args = p.parse_args()
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        p.error(f"--configs: choose from {', '.join(CONFIGS)}, got {args.configs!r}")
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    if not cases or any(c not in CASES for c in cases):
        p.error(f"--cases: choose from {', '.join(CASES)}, got {args.cases!r}")
    if args.quick:
        cases = ["nav3"]
    if args.iterations < 2:
        p.error("--iterations must be at least 2 (the first is not counted)")
    torch.set_num_threads(1)
    print(f"machine: {machine(f'torch {torch.__version__}', '1 torch thread')}")
    print(f"new default: {' '.join(set_flags(NEW_DEFAULT))}")
    print(f"today: {' '.join(set_flags(TODAY))} (β: Table I's)")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name) if args.keep is None else args.keep
        tmp.mkdir(parents=True, exist_ok=True)
        parts = set(args.parts)
        if 1 in parts:
            activation_ratios(
                episodes=20 if args.quick else 100, activations=30 if args.quick else None
            )
        if 2 in parts:
            rollout_ratio(episodes=20 if args.quick else 100, tmp=tmp)
        if 3 in parts:
            wire_ratio()
        if 4 in parts:
            iteration_breakdown(
                tmp,
                configs,
                [CASES[c] for c in cases],
                episodes=20 if args.quick else 100,
                iterations=args.iterations,
            )
        if 5 in parts:
            scaling(
                [2500, 10_000] if args.quick else [2500, 10_000, 40_000],
                [3, 6] if args.quick else [3, 6, 12],
                configs,
            )


if __name__ == "__main__":
    main()
