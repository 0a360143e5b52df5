"""How well each critic design predicts the team's return on treasure collection N = 8, on the
same samples: centralized TRPO's one critic (the 8 agents' concatenated observations, the team
reward) against the sum of 8 per-agent critics (each on its agent's own observation and
reward), as MATRPO, team_advantage and agent_critics use.

    .venv/bin/python results/treasure8_diagnosis/critic_probe.py   # critic_probe.txt

Per seed (0-4) the centralized learner's initial policy acts, unchanged, for ITERATIONS
iterations of the Fig. 2 budget (10k steps); after each rollout every critic is fitted as in
training (`Agent.fit_critic`, after the advantages are computed). Each iteration's
advantages are those a policy step would use: Â from the one critic, Σ_q Â^q from the
per-agent ones, both centred and unscaled estimates of the same team advantage, so the
better baseline gives the smaller variance. Reported: Var(Â) averaged over the last `LAST`
iterations, mean ± 95% Student-t over seeds, and the ratio of the two per seed. (The
explained variance of each design's λ-return targets would not compare them: the targets
contain the design's own V.)
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "fig2"))
import fig2  # noqa: E402  (results/fig2/fig2.py: the tables' statistics)

from agent_node.inprocess import agent_critic_learners, rollout  # noqa: E402
from env_server import open_env  # noqa: E402
from matrpo.experiments import configs, parse_args  # noqa: E402

ITERATIONS = 30
"""rollouts of the fixed policy; the critics are fitted after each."""
LAST = 10
"""the last iterations averaged: the critics have had ITERATIONS − LAST fits to settle."""
SEEDS = [0, 1, 2, 3, 4]


def probe(seed: int) -> dict[str, float]:
    """Var(Â) of both critic designs, averaged over the last LAST iterations, for seed
    `seed`'s initial centralized policy."""
    args = parse_args(
        ["--methods", "centralized", "--task", "treasure", "--hunters", "6", "--banks", "2"]
        + ["--seeds", str(seed), "--iterations", str(ITERATIONS), "--episodes", "100"]
        + ["--steps", "100", "--out", "unused"]
    )
    ((_, cfg),) = [(m, c) for m, c in configs(args) if m == "centralized"]
    cfg = dataclasses.replace(cfg, torch_threads=1)
    torch.set_num_threads(1)
    env = open_env(cfg)
    agents = agent_critic_learners(cfg)
    *critics, central = agents
    out: dict[str, list[float]] = {"var_joint": [], "var_sum": []}
    try:
        for k in range(ITERATIONS):
            rollout(cfg, env, agents, k)
            central.prepare()
            for c in critics:
                c.prepare()
            joint = central.batch_advantages()
            team = sum(c.batch_advantages() for c in critics)
            if k >= ITERATIONS - LAST:
                out["var_joint"].append(float(joint.var()))
                out["var_sum"].append(float(team.var()))
            for a in agents:
                a.fit_critic()
                a.end_iteration()
    finally:
        env.close()
    return {k: float(np.mean(v)) for k, v in out.items()}


def main() -> None:
    per_seed = [probe(s) for s in SEEDS]
    print(
        f"Treasure N = 8, the initial centralized policy of seeds {SEEDS}, iterations "
        f"{ITERATIONS - LAST}-{ITERATIONS - 1} of {ITERATIONS} (critics fitted after each)"
    )
    print()
    print("| critic | Var(Â) of the team advantage |")
    print("|---|---|")
    for name, key in (("one, on all observations", "var_joint"), ("sum of 8 per-agent", "var_sum")):
        mean, half, _ = fig2.interval([p[key] for p in per_seed])
        print(f"| {name} | {mean:.1f} ± {half:.1f} |")
    ratio = [p["var_joint"] / p["var_sum"] for p in per_seed]
    mr, hr, _ = fig2.interval(ratio)
    print()
    print(
        f"Var(Â) one / sum, per seed: {', '.join(f'{r:.2f}' for r in ratio)} ({mr:.2f} ± {hr:.2f})"
    )


if __name__ == "__main__":
    main()
