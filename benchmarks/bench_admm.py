"""Speed of the policy update and of the bus, measured side by side in one run (issue 6).

Prints:
1. ADMM activation wall time ÷ one full-batch VJP per agent, for the default update and with
   each fast path switched off (nav N=3, M = B·T samples of a real rollout, one thread);
2. rollout throughput over the bus ÷ in-process rollout (same envs, policies and seeds);
3. payload bytes per link activation ÷ (N·M·4);
4. one policy iteration's wall time over the real processes for navigation N=3 and 6 and
   treasure 6+2 (paper settings), split into rollout, critic, ADMM compute and waiting;
5. how one agent's per-iteration ADMM cost grows with N and M.

    .venv/bin/python benchmarks/bench_admm.py            # everything (about 15 minutes)
    .venv/bin/python benchmarks/bench_admm.py --quick    # smaller sizes, parts 1-3 and 5
    .venv/bin/python benchmarks/bench_admm.py --parts 2  # only the rollout ratio
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from agent_node import inprocess
from agent_node.learner import MatrpoLearner
from agent_node.log_ratio import make_weighted_jacobian_transpose
from agent_node.policy import FactoredPolicy, flat_params
from agent_node.steps import make_learners
from bus import LinkMsg
from env_server import BatchedEnv
from run_contract.config import RunConfig
from run_contract.hyperparameters import UpdateConfig
from topology import incident_edges, ring

FAST_PATHS = {
    "default": {},
    "no warm start": {"warm_start": False},
    "Krylov recycling (last 20 directions)": {"cg_recycle": 20},
    "Krylov recycling (last 40 directions)": {"cg_recycle": 40},
    "recycling 40 + guard KL only": {"cg_recycle": 40, "guard_merit": False},
    "Fisher on every sample (stride 1)": {"fisher_stride": 1},
    "autograd Jacobians (torch.func)": {"closed_form_jacobians": False},
    "CG to 1e-10 (10 iterations)": {"cg_tol": 1e-10},
    "guard KL only (no merit check)": {"guard_merit": False},
    "guard off": {"guard": False},
}


def timed(fn, repeat: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def prepared_agents(cfg: RunConfig) -> list:
    """Agents after one real rollout, with scaled advantages (ready for ADMM)."""
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    agents = make_learners(cfg)
    inprocess.rollout(cfg, env, agents, 0)
    inprocess.scale_advantages(cfg, agents)
    return agents


def activation_ratios(episodes: int, rounds: int) -> None:
    print(
        f"\n1. ADMM activation ÷ one full-batch VJP (nav N=3, M={episodes * 100}, {rounds} rounds)"
    )
    base = RunConfig(episodes=episodes, steps=100)
    agents = prepared_agents(base)
    graph = ring(3)
    a0 = agents[0]
    b = a0._batch
    _, jt = make_weighted_jacobian_transpose(a0.policy, a0.theta, b["obs"], b["actions"])
    w = torch.randn(3, b["obs"].shape[0])

    def vjp_ms() -> float:
        """One VJP, the median of 7, timed right before each configuration (the machine's
        speed drifts: a ratio is only fair against a VJP measured at the same time)."""
        jt(w)
        return 1e3 * statistics.median(timed(lambda: jt(w), 1) for _ in range(7))

    print(
        f"   {'configuration':36s} {'ms/activation':>13s} {'VJP ms':>7s} {'÷ VJP':>7s} "
        f"{'CG its':>7s} {'residual_last':>13s} {'KL/(δ/N)':>9s}"
    )
    for name, change in FAST_PATHS.items():
        vjp = vjp_ms()
        upd = dataclasses.replace(base.update, **change)
        learners = {a.q: a.learner(incident_edges(graph, a.q), upd) for a in agents}
        start = time.perf_counter()
        stats = inprocess.run_admm(learners, [(e,) for e in graph.edges] * (rounds // 3))
        per = (time.perf_counter() - start) / sum(len(s) for s in stats)
        last = [s for r in stats[-3:] for s in r]
        cg = statistics.mean(s.cg_iterations for r in stats for s in r)
        kl = max(lr.kl(lr.theta) for lr in learners.values()) / upd.max_kl
        print(
            f"   {name:36s} {per * 1e3:13.1f} {vjp:7.1f} {per * 1e3 / vjp:7.2f} {cg:7.2f} "
            f"{statistics.mean(s.residual for s in last):13.3f} {kl:9.2f}"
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
        "C = rollout chunks pipelined over the bus)"
    )
    iterations = 4
    bus_s: dict[int, float] = {}
    for c in chunks:
        run_dir = tmp / f"rollout-{c}"
        run_launcher(
            run_dir,
            [
                "--episodes",
                str(episodes),
                "--steps",
                "100",
                "--iterations",
                str(iterations),
                "--admm-activations",
                "3",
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
    print(f"   in-process (one batch): {steps / in_s:,.0f} env steps/s")
    for c, s in bus_s.items():
        print(
            f"   over the bus, C = {c}: {steps / s:,.0f} env steps/s, ratio {in_s / s:.2f} "
            "(target ≥ 0.9)"
        )


def wire_ratio() -> None:
    print("\n3. payload bytes per link activation ÷ (N·M·4)")
    for n, m in ((3, 10_000), (6, 10_000), (8, 10_000)):
        payload = LinkMsg(0, 0, 0, (0, 1), np.zeros((n, m), np.float32)).encode()
        print(
            f"   N={n}, M={m}: {len(payload):,} bytes, ratio {len(payload) / (n * m * 4):.5f} "
            "(only r travels; y is identical on both ends)"
        )


def iteration_breakdown(tmp: Path) -> None:
    print(
        "\n4. one policy iteration over the real processes (paper settings, B=100, T=100), "
        "seconds, iteration 1 (0 includes start-up), mean over agents"
    )
    cases = {
        "navigation N=3 (K=100)": [
            "--task",
            "navigation",
            "--agents",
            "3",
            "--admm-activations",
            "100",
        ],
        "navigation N=6 (K=150)": [
            "--task",
            "navigation",
            "--agents",
            "6",
            "--admm-activations",
            "150",
        ],
        "treasure 6+2 (K=200)": [
            "--task",
            "treasure",
            "--hunters",
            "6",
            "--banks",
            "2",
            "--admm-activations",
            "200",
            "--beta",
            "5",
            "--max-kl",
            "0.001",
        ],
    }
    print(
        f"   {'task':24s} {'rollout':>8s} {'critic':>7s} {'ADMM compute':>12s} "
        f"{'ADMM wait':>9s} {'iteration':>9s}"
    )
    for name, args in cases.items():
        run_dir = tmp / name.split()[0] / name.split()[1]
        run_launcher(run_dir, [*args, "--episodes", "100", "--steps", "100", "--iterations", "2"])
        n = RunConfig.load(run_dir / "config.json").agents
        last = [m[1] for m in read_metrics(run_dir, n)]
        returns = [json.loads(x) for x in (run_dir / "env_server" / "returns.jsonl").open()]
        wall = returns[1]["wall_s"] - returns[0]["wall_s"]
        cols = [
            statistics.mean(m.get(k, 0.0) for m in last)
            for k in ("time/rollout_s", "time/critic_s", "time/admm_compute_s", "time/admm_wait_s")
        ]
        print(f"   {name:24s} " + " ".join(f"{c:8.2f}" for c in cols) + f" {wall:9.2f}")


def scaling(sizes_m: list[int], sizes_n: list[int], activations: int = 100) -> None:
    print(
        f"\n5. one agent's ADMM cost per iteration (ring, cyclic, K={activations}, synthetic "
        "samples, 2 hidden layers of 128)"
    )
    print(
        f"   {'N':>3s} {'M':>7s} {'ms/activation':>13s} {'÷ VJP':>7s} {'activations/agent':>17s} "
        f"{'ADMM s/iteration':>16s}"
    )
    for n in sizes_n:
        for m in sizes_m:
            gen = torch.Generator().manual_seed(0)
            torch.manual_seed(0)
            policy = FactoredPolicy(4 * n + 2, n, 5)
            obs = torch.randn(m, 4 * n + 2, generator=gen)
            actions = torch.randint(0, 5, (m, n), generator=gen)
            adv = torch.randn(m, generator=gen)
            theta = flat_params(policy)
            _, jt = make_weighted_jacobian_transpose(policy, theta, obs, actions)
            vjp_s = timed(lambda jt=jt, m=m, n=n: jt(torch.ones(n, m)), 3)
            edges = incident_edges(ring(n), 0)
            learner = MatrpoLearner(0, policy, theta, obs, actions, adv, edges, UpdateConfig())

            def one(learner=learner, edge=edges[0]):
                r = learner.activate(edge)
                learner.complete(edge, -0.9 * r)

            per = timed(one, 5)
            share = 2 * activations / n  # each of the n ring edges appears K/n times
            print(
                f"   {n:3d} {m:7d} {per * 1e3:13.1f} {per / vjp_s:7.2f} {share:17.1f} "
                f"{per * share:16.2f}"
            )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes; skip part 4")
    p.add_argument(
        "--parts",
        type=int,
        nargs="+",
        default=[1, 2, 3, 4, 5],
        help="which parts to run (default all)",
    )
    args = p.parse_args()
    torch.set_num_threads(1)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, torch {torch.__version__}, 1 torch thread"
    )
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        parts = set(args.parts)
        if 1 in parts:
            activation_ratios(episodes=20 if args.quick else 100, rounds=12 if args.quick else 30)
        if 2 in parts:
            rollout_ratio(episodes=20 if args.quick else 100, tmp=tmp)
        if 3 in parts:
            wire_ratio()
        if 4 in parts and not args.quick:
            iteration_breakdown(tmp)
        if 5 in parts:
            scaling(
                [2500, 10_000] if args.quick else [2500, 10_000, 40_000],
                [3, 6] if args.quick else [3, 6, 12],
            )


if __name__ == "__main__":
    main()
