"""One critic fit (`Agent.fit_critic`): the minibatch steps by hand against autograd + Adam.step.

A fit is the paper's: 10k samples, 3 epochs of 64-sample Adam steps (about 470 steps), on
the critic of one agent of each Table I setting (two layers of 128 SELU units, one torch
thread, float32). The two fits start from the same critic, optimizer state and permutation
stream, run alternately `--repeats` times, and must end bit-identical (checked here as in
tests/agent_node/test_critic_fit.py); the table gives the median seconds per fit of each and
their ratio, measured side by side in one run.

    .venv/bin/python benchmarks/bench_critic.py             # about a minute
    .venv/bin/python benchmarks/bench_critic.py --repeats 3 # quicker
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from agent_node.agent import Agent
from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig
from run_contract.plumbing import machine
from run_contract.sizes import obs_dims

SETTINGS = [
    ("navigation N=3", obs_dims("navigation", 3, 0, 0)[0]),
    ("navigation N=6", obs_dims("navigation", 6, 0, 0)[0]),
    ("treasure 6+2 (hunter)", obs_dims("treasure", 8, 6, 2)[0]),
    ("treasure 9+3 (hunter)", obs_dims("treasure", 12, 9, 3)[0]),
]
SAMPLES = 100 * 100  # Table I: 100 paths × 100 steps


def autograd_fit(agent: Agent) -> float:
    """The fit as torch users write it (and as Agent.fit_critic did until session 12)."""
    cfg, batch = agent.critic_cfg, agent._batch
    obs, targets = batch["critic_obs"], batch["targets"]
    n = obs.shape[0]
    total = 0.0
    for _ in range(cfg.epochs):
        order = torch.randperm(n, generator=agent.critic_gen)
        total = 0.0
        for start in range(0, n, cfg.minibatch):
            idx = order[start : start + cfg.minibatch]
            loss = 0.5 * (agent.critic(obs[idx]) - targets[idx]).pow(2).mean()
            agent.optimizer.zero_grad()
            loss.backward()
            agent.optimizer.step()
            total += loss.item() * idx.numel()
    return total / n


def timed(fit, agent: Agent) -> tuple[float, float]:
    start = time.perf_counter()
    loss = fit(agent)
    return time.perf_counter() - start, loss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="fits of each, alternated")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"machine: {machine()}; torch {torch.__version__}, 1 thread, float32")
    print(f"{'setting':<24}{'obs':>5}{'autograd s':>12}{'by hand s':>11}{'ratio':>8}")
    for name, dim in SETTINGS:
        agent = Agent("matrpo", 0, dim, 3, 0, UpdateConfig(), CriticConfig(), NetworkConfig())
        gen = torch.Generator().manual_seed(0)
        agent._batch = {
            "critic_obs": torch.randn(SAMPLES, dim, generator=gen),
            "targets": 10 * torch.randn(SAMPLES, generator=gen),
        }
        ref = copy.deepcopy(agent)
        old, new = [], []
        for _ in range(args.repeats):
            t_old, loss_old = timed(autograd_fit, ref)
            t_new, loss_new = timed(Agent.fit_critic, agent)
            old.append(t_old)
            new.append(t_new)
            same = loss_old == loss_new and all(
                torch.equal(p, q)
                for p, q in zip(agent.critic.parameters(), ref.critic.parameters(), strict=True)
            )
            if not same:
                raise SystemExit(f"{name}: the fits differ; the by-hand step is not autograd's")
        a, b = statistics.median(old), statistics.median(new)
        print(f"{name:<24}{dim:>5}{a:>12.3f}{b:>11.3f}{a / b:>8.2f}")


if __name__ == "__main__":
    main()
