"""Does an agent's acting head move along the team step? One real rollout, several ADMM steps.

    .venv/bin/python results/admm_variants/team_step.py [SEED]

Navigation N = 3, iteration 0 (20 episodes × 100 steps, seed SEED, default 0). For each ADMM
step, after ADMM and the step's own end of iteration (`finalize`), per agent q: the cosine
between its acting head's log-ratios on the M samples and those of the reference step (the
natural-gradient step of the pooled team advantage Σ_p Â^p for head q on agent q's own
network, Fisher on every sample, scaled to δ/N: what consensus should converge to), the ratio
of their team gains (1/M)(Σ_p Â^p)ᵀ log-ratio, and the acting head's exact KL / (δ/N).
"""

from __future__ import annotations

import sys

import torch

from agent_node import inprocess
from agent_node.cg import conjugate_gradient
from agent_node.fisher import make_fisher_vector_product
from agent_node.learner import run_admm
from agent_node.log_ratio import log_ratios, make_weighted_jacobian_transpose
from agent_node.steps import make_learners
from env_server import BatchedEnv
from run_contract.config import RunConfig, paper_update, with_overrides
from run_contract.hyperparameters import PAPER_STEP
from topology import build, incident_edges, schedule

STEPS = {
    "today (paper step, cyclic, K = 100)": (
        [f"update.{k}={v}" for k, v in PAPER_STEP.items()]
        + ["schedule=cyclic", "update.guard_keeps_previous=true"]
    ),
    "Fisher closed form + copies (jacobi, stopping)": ["update.primal=fisher"],
    "Gauss-Newton, network heads (jacobi, stopping)": ["update.other_heads=network"],
    "the default (Gauss-Newton + copies, jacobi, stopping)": [],
}


def main(seed: int) -> None:
    torch.set_num_threads(1)
    base = paper_update(RunConfig(episodes=20, steps=100, iterations=1, seed=seed))
    env = BatchedEnv(base.task, base.episodes, base.seed, **base.env_kwargs())
    agents = make_learners(base)
    inprocess.rollout(base, env, agents, 0)
    inprocess.scale_advantages(base, agents)
    for agent in agents:
        agent.fit_critic()
    team = sum(a.batch_advantages() for a in agents)
    graph = build(base.topology, base.agents)
    reference = {}
    for a in agents:
        lr = a.learner(incident_edges(graph, a.q))
        q, obs, actions = a.q, lr.obs, lr.actions
        logp_old, jt = make_weighted_jacobian_transpose(a.policy, a.theta, obs, actions)
        w = torch.zeros_like(logp_old)
        w[q] = team
        fvp = make_fisher_vector_product(a.policy, a.theta, obs, 1e-3, 1, heads=[q])
        s = conjugate_gradient(fvp, jt(w), 50, 1e-8).x
        step = s * (2 * base.update.max_kl / float(s @ fvp(s))) ** 0.5
        ratio = log_ratios(a.policy, a.theta + step, obs, actions, logp_old)[q]
        reference[q] = (ratio, float((team * ratio).mean()))
    print(
        "| ADMM step | primal steps | cosine to the team step | team gain ratio "
        "| acting KL / (δ/N) |"
    )
    print("|---|---|---|---|---|")
    for name, assignments in STEPS.items():
        cfg = with_overrides(base, assignments)
        upd = cfg.update
        learners = {a.q: a.learner(incident_edges(graph, a.q), upd) for a in agents}
        run_admm(learners, schedule(graph, cfg.schedule, upd.admm_activations, cfg.seed, 0))
        cells = []
        for q, learner in learners.items():
            theta = learner.finalize()
            ratio = log_ratios(
                learner.policy, theta, learner.obs, learner.actions, learner.logp_old
            )[q]
            ref, gain = reference[q]
            cos = float(ratio @ ref / (ratio.norm() * ref.norm()))
            cells.append(
                (cos, float((team * ratio).mean()) / gain, learner.acting_kl(theta) / upd.max_kl)
            )
        steps = "/".join(str(lr.primal_steps) for lr in learners.values())
        cols = [" / ".join(f"{c[i]:.2f}" for c in cells) for i in range(3)]
        print(f"| {name} | {steps} | {cols[0]} | {cols[1]} | {cols[2]} |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
