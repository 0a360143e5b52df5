"""The end-of-activation consensus residual over ADMM rounds within one policy iteration.

    .venv/bin/python results/residual_curve.py            # nav N = 3, 20 episodes, seeds 0 1

One real rollout per seed (the first iteration of the small budget), then 300 rounds of the
cyclic schedule on the ring (100 per link); prints the mean residual ‖rⁱ + rʲ‖/‖rⁱ‖ of the
round's two endpoints, averaged over three rounds, at a few round numbers.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_admm import prepared_agents  # noqa: E402

from agent_node import inprocess  # noqa: E402
from run_contract.config import RunConfig  # noqa: E402
from topology import incident_edges, ring  # noqa: E402

ROUNDS = (0, 3, 6, 15, 30, 60, 99, 150, 297)


def main() -> None:
    torch.set_num_threads(1)
    for seed in (0, 1):
        agents = prepared_agents(RunConfig(episodes=20, steps=100, seed=seed))
        graph = ring(3)
        learners = {a.q: a.learner(incident_edges(graph, a.q)) for a in agents}
        stats = inprocess.run_admm(learners, [(e,) for e in graph.edges] * 100)
        res = [statistics.mean(s.residual for s in r) for r in stats]
        cells = " ".join(f"{k}:{statistics.mean(res[k : k + 3]):.2f}" for k in ROUNDS)
        print(f"seed {seed}  round:residual  {cells}")


if __name__ == "__main__":
    main()
