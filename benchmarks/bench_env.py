"""Environment steps per second: mpe2's own parallel_env loop vs env_server.BatchedEnv.

One "env step" is one step of one copy (all N agents act). The mpe2 baseline steps B
unmodified mpe2 ``parallel_env``s one by one (mpe2's ``simple_spread`` / ``collect_treasure``),
resetting each at the end of its episode: the per-env Python loop a trainer would otherwise
run. ``BatchedEnv`` is measured with both backends. Actions are uniform random, drawn
before timing.

    .venv/bin/python benchmarks/bench_env.py            # the paper's batch: 100 copies
    .venv/bin/python benchmarks/bench_env.py --quick    # a few seconds
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from env_server import BatchedEnv  # noqa: E402
from env_server.factory import make_mpe2_original  # noqa: E402
from run_contract.plumbing import machine  # noqa: E402

N_ACTIONS = 5
PAPER_STEPS_PER_ITER = 100 * 100  # 100 paths x 100 steps (Table I)
PAPER_ITERS = 500

CONFIGS: list[tuple[str, str, dict, Callable]] = [
    (
        "navigation N=3",
        "navigation",
        {"n_agents": 3},
        lambda mc: make_mpe2_original("navigation", mc, n_agents=3),
    ),
    (
        "navigation N=6",
        "navigation",
        {"n_agents": 6},
        lambda mc: make_mpe2_original("navigation", mc, n_agents=6),
    ),
    (
        "treasure 6+2",
        "treasure",
        {"hunters": 6, "banks": 2},
        lambda mc: make_mpe2_original("treasure", mc, hunters=6, banks=2),
    ),
]


def bench_mpe2_loop(make: Callable, n_envs: int, n_batch_steps: int, max_cycles: int) -> float:
    """Env steps per second of B mpe2 parallel envs stepped one by one."""
    envs = [make(max_cycles) for _ in range(n_envs)]
    for b, env in enumerate(envs):
        env.reset(seed=b)
    names = envs[0].possible_agents
    acts = np.random.default_rng(0).integers(0, N_ACTIONS, (n_batch_steps, n_envs, len(names)))
    start = time.perf_counter()
    for t in range(n_batch_steps):
        for b, env in enumerate(envs):
            env.step({name: int(a) for name, a in zip(names, acts[t, b], strict=True)})
            if not env.agents:
                env.reset()
    return n_envs * n_batch_steps / (time.perf_counter() - start)


def bench_batched(
    task: str, kwargs: dict, backend: str, n_envs: int, n_batch_steps: int, max_cycles: int
) -> float:
    """Env steps per second of BatchedEnv (automatic resets included)."""
    env = BatchedEnv(task, n_envs, seed=0, backend=backend, max_cycles=max_cycles, **kwargs)
    env.reset()
    acts = np.random.default_rng(0).integers(0, N_ACTIONS, (n_batch_steps, n_envs, env.n_agents))
    start = time.perf_counter()
    for t in range(n_batch_steps):
        env.step(acts[t])
    return n_envs * n_batch_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n-envs", type=int, default=100, help="copies B (paper: 100)")
    parser.add_argument("--steps", type=int, default=300, help="batched steps, vector backend")
    parser.add_argument("--slow-steps", type=int, default=30, help="batched steps, mpe2 loops")
    parser.add_argument("--max-cycles", type=int, default=100, help="episode length")
    parser.add_argument("--quick", action="store_true", help="B=20, few steps")
    args = parser.parse_args()
    if args.quick:
        args.n_envs, args.steps, args.slow_steps = 20, 100, 10

    print(f"machine: {machine(f'numpy {np.__version__}')}")
    print(
        f"B={args.n_envs} copies, episodes of {args.max_cycles} steps, "
        f"{args.steps} batched steps (vector) / {args.slow_steps} (mpe2 loops), random actions"
    )
    header = (
        f"{'task':<16}{'mpe2 loop':>12}{'Batched mpe2':>14}{'Batched vector':>16}"
        f"{'vector/mpe2':>13}{'s/iter mpe2':>13}{'s/iter vec':>12}"
    )
    print(header)
    print("-" * len(header))
    for label, task, kwargs, make in CONFIGS:
        base = bench_mpe2_loop(make, args.n_envs, args.slow_steps, args.max_cycles)
        ours_mpe2 = bench_batched(
            task, kwargs, "mpe2", args.n_envs, args.slow_steps, args.max_cycles
        )
        vec = bench_batched(task, kwargs, "vector", args.n_envs, args.steps, args.max_cycles)
        print(
            f"{label:<16}{base:>12,.0f}{ours_mpe2:>14,.0f}{vec:>16,.0f}{vec / base:>12.0f}x"
            f"{PAPER_STEPS_PER_ITER / base:>13.2f}{PAPER_STEPS_PER_ITER / vec:>12.3f}"
        )
    print(
        f"(env steps per second; s/iter = seconds of stepping per training iteration of "
        f"{PAPER_STEPS_PER_ITER} steps, x{PAPER_ITERS} iterations per run)"
    )


if __name__ == "__main__":
    main()
