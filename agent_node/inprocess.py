"""The whole run in one process: the reference the multi-process run is proven equal to.

It drives the same `Agent` objects through the same steps as the agent processes do over the
bus — same seeds, same schedule, same sample order — but hands data across in memory. Used by
the equivalence tests, the demo's sanity check and fast experiments.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agent_node.agent import Agent, solve_trust_region, timed
from agent_node.learner import run_admm
from agent_node.steps import (
    act_on,
    advantage_scales,
    make_learner,
    make_learners,
    pooled_scale,
    record_step,
)
from agent_node.trpo import joint_problem
from env_server import BatchedEnv, open_env
from run_contract.config import RunConfig
from run_contract.roles import Mode
from topology import incident_edges, run_graph, schedule

log = logging.getLogger("agent_node.inprocess")


def scale_advantages(cfg: RunConfig, agents: list[Agent]) -> None:
    """GAE from each agent's rollout, centred and divided by the run's advantage scale."""
    sums = [a.prepare() for a in agents]
    for agent, scale in zip(agents, advantage_scales(cfg, sums, cfg.samples), strict=True):
        agent.set_scale(scale)


def record_update_time(agent: Agent, scaling: float) -> None:
    """`time/update_s`: the agent's share `scaling` of the advantages, its critic fit and its
    policy step, the whole update as an agent process measures it."""
    agent.stats["time/update_s"] = (
        scaling + agent.stats["time/critic_s"] + agent.stats["time/policy_step_s"]
    )


def update_agents(cfg: RunConfig, agents: list[Agent], iteration: int) -> None:
    """Advantages, critic fits and the policy update of every agent for one iteration.

    Each agent's `time/policy_step_s` is its TRPO step, or its share (1/N) of the ring's
    ADMM, which runs the agents one after another here; `time/update_s` adds its share of the
    advantages and its critic fit, as an agent process measures its whole update."""
    start = time.perf_counter()
    scale_advantages(cfg, agents)
    scaling = (time.perf_counter() - start) / len(agents)
    for agent in agents:
        with timed(agent, "time/critic_s"):
            agent.fit_critic()
    if not cfg.mode.runs_admm:
        for agent in agents:
            with timed(agent, "time/policy_step_s"):
                agent.trpo_update()
    else:
        graph = run_graph(cfg)
        start = time.perf_counter()
        learners = {a.q: a.learner(incident_edges(graph, a.q)) for a in agents}
        rounds = schedule(graph, cfg.schedule, cfg.update.admm_activations, cfg.seed, iteration)
        run_admm(learners, rounds)
        elapsed = time.perf_counter() - start
        for agent in agents:
            agent.finish_admm(learners[agent.q])
            agent.stats["time/policy_step_s"] = elapsed / len(agents)
    for agent in agents:
        record_update_time(agent, scaling)


def share_team_advantage(cfg: RunConfig, agents: list[Agent]) -> float:
    """Give every independent-TRPO agent the team advantage Σ_q Â^q (each agent's GAE under
    the pooled scale, as MATRPO's) to step on, for the diagnostic references; returns each
    agent's share of the seconds it took. `cfg.mode` must be 'independent'."""
    if cfg.mode is not Mode.INDEPENDENT:
        raise ValueError("the team-advantage references run independent-TRPO agents")
    start = time.perf_counter()
    scale = pooled_scale([a.prepare() for a in agents], cfg.samples)
    for agent in agents:
        agent.set_scale(scale)
    team = sum(a.batch_advantages() for a in agents)
    for agent in agents:  # the critics fit their own targets: only the policy steps change
        agent.replace_advantages(team)
    return (time.perf_counter() - start) / len(agents)


def update_with_team_advantage(cfg: RunConfig, agents: list[Agent], iteration: int) -> None:
    """Diagnostic reference, NOT a decentralized method: independent-TRPO agents (own head,
    own critic) that all step on the team advantage Σ_q Â^q (pooled scale, as MATRPO).

    At consensus the linearised MATRPO problem drives every agent's own head by Σ_q Â^q
    (eq. 23 with Υ^n(θ^i) = Υ^n(θ^n)), so this is what MATRPO approaches when ADMM converges,
    with the agents' private advantages pooled in one place. `cfg.mode` must be
    'independent'. Used by `matrpo-experiment --methods team_advantage` only.
    """
    scaling = share_team_advantage(cfg, agents)
    for agent in agents:
        with timed(agent, "time/critic_s"):
            agent.fit_critic()
        with timed(agent, "time/policy_step_s"):
            agent.trpo_update()
        record_update_time(agent, scaling)


def update_with_one_region(cfg: RunConfig, agents: list[Agent], iteration: int) -> None:
    """Diagnostic reference, NOT a decentralized method: the N independent-TRPO agents'
    policies (each on its own observation) stepped as one product policy under one trust
    region, on the team advantage Σ_q Â^q of `update_with_team_advantage`.

    One `trpo_step` on `trpo.joint_problem` of the agents' problems: Σ_q KL_q ≤ δ (the one
    bound of centralized TRPO, `update.max_kl`), one step size and one line search on the
    product's surrogate, where team_advantage bounds each KL_q by δ. Against agent_critics
    (one network on the concatenated observations under the same bound and advantages) it
    isolates the policy network; against team_advantage, the one trust region. Each agent
    records its own KL_q as `trpo/kl`, and the joint step's improvement, step fraction and CG
    residual. `cfg.mode` must be 'independent'. Used by
    `matrpo-experiment --methods one_region` only.
    """
    scaling = share_team_advantage(cfg, agents)
    for agent in agents:
        with timed(agent, "time/critic_s"):
            agent.fit_critic()
    start = time.perf_counter()
    problems = [a.trust_region_problem() for a in agents]
    step = solve_trust_region(joint_problem(problems), cfg.update)
    elapsed = time.perf_counter() - start
    sizes = [p.theta.numel() for p in problems]
    for agent, problem, theta in zip(agents, problems, step.theta.split(sizes), strict=True):
        own = dataclasses.replace(step, theta=theta)
        agent.accept_step(own, kl=problem.kl(theta) if step.fraction else 0.0)
        agent.stats["time/policy_step_s"] = elapsed / len(agents)
        record_update_time(agent, scaling)


def agent_critic_learners(cfg: RunConfig) -> list[Agent]:
    """The learners of `update_with_agent_critics`: agent q's independent-TRPO learner for
    every q (only their critics are trained), then the centralized learner of `cfg`, which
    acts for the whole team (the rollout writes its actions last)."""
    if cfg.mode is not Mode.CENTRALIZED:
        raise ValueError("the agent-critics reference runs a centralized learner")
    own = dataclasses.replace(cfg, mode=Mode.INDEPENDENT)
    return [make_learner(own, q) for q in range(cfg.agents)] + make_learners(cfg)


def update_with_agent_critics(cfg: RunConfig, agents: list[Agent], iteration: int) -> None:
    """Diagnostic reference, NOT a method of the paper: centralized TRPO (one policy on every
    observation, one trust region) stepping on Σ_q Â^q from N per-agent critics, each on agent
    q's own observation and reward as MATRPO's and `update_with_team_advantage`'s are, instead
    of on Â from its one critic on the concatenated observations and the team reward (which is
    not fitted). `agents` as `agent_critic_learners` builds them; the sum is scaled by its own
    std, as centralized TRPO scales its advantages."""
    *critics, central = agents
    if (
        not central.role.is_central
        or len(critics) != cfg.agents
        or any(c.role is not Mode.INDEPENDENT for c in critics)
    ):
        raise ValueError("expected agent q's independent learner for every q, then the central one")
    start = time.perf_counter()
    central.prepare()  # its batch: observations, actions (its own critic's advantages unused)
    for critic in critics:
        critic.prepare()
    team = sum(c.batch_advantages() for c in critics)  # each centred: so is the sum
    central.replace_advantages(team)
    (scale,) = advantage_scales(cfg, [float((team * team).sum())], cfg.samples)
    central.set_scale(scale)
    scaling = time.perf_counter() - start
    for critic in critics:
        with timed(critic, "time/critic_s"):
            critic.fit_critic()
    with timed(central, "time/policy_step_s"):
        central.trpo_update()
    central.stats["time/critic_s"] = sum(c.stats["time/critic_s"] for c in critics)
    record_update_time(central, scaling)


@dataclass
class IterationResult:
    """What the env server would log for one iteration, plus each learner's metrics."""

    iteration: int
    team_return: float
    agent_returns: list[float]
    env_steps: int
    wall_s: float
    agent_metrics: list[dict[str, float]] = field(default_factory=list)


def rollout(cfg: RunConfig, env: BatchedEnv, agents: list[Agent], iteration: int) -> np.ndarray:
    """B episodes × T steps in lockstep; returns the (B, N) per-agent reward sums.

    Each learner acts for the agents it views, in list order: where two act for one agent
    (`agent_critic_learners`), the later one's actions are taken, and every learner records
    the actions taken."""
    obs = env.reset(seed=cfg.reset_seed(iteration))
    totals = np.zeros((cfg.episodes, env.n_agents))
    views = [a.role.views(a.q, cfg.agents) for a in agents]
    ended: np.ndarray | None = None  # step 0: every episode was just reset
    for _ in range(cfg.steps):
        acts = [act_on(a, [obs[v] for v in vs], ended) for a, vs in zip(agents, views, strict=True)]
        # (B, N) choices, or (B, N, d) vectors for box action spaces
        joint = np.zeros((cfg.episodes, cfg.agents, *acts[0].shape[2:]), dtype=acts[0].dtype)
        for vs, act in zip(views, acts, strict=True):
            joint[:, vs] = act
        res = env.step(joint)
        totals += res.rewards
        for a, vs in zip(agents, views, strict=True):
            record_step(
                a,
                view_obs=[obs[v] for v in vs],
                joint_actions=joint,
                view_rewards=[res.rewards[:, v] for v in vs],
                view_terminated=[res.terminated[:, v] for v in vs],
                view_truncated=[res.truncated[:, v] for v in vs],
                view_final_obs=[res.final_obs[v] for v in vs],
            )
        obs, ended = res.obs, res.ended
    return totals


def train_inprocess(
    cfg: RunConfig,
    on_iteration: Callable[[IterationResult], None] | None = None,
    agents: list[Agent] | None = None,
    update: Callable[[RunConfig, list[Agent], int], None] = update_agents,
) -> list[Agent]:
    """Run `cfg.iterations` policy iterations in this process; returns the trained learners.

    `update` replaces the policy update (a diagnostic reference such as
    `update_with_team_advantage`); the default is the run's method."""
    env = open_env(cfg)
    agents = agents if agents is not None else make_learners(cfg)
    start = time.perf_counter()
    first = agents[0].iteration
    try:
        for k in range(first, cfg.iterations):
            t0 = time.perf_counter()
            totals = rollout(cfg, env, agents, k)
            for a in agents:
                a.stats["time/rollout_s"] = time.perf_counter() - t0
            update(cfg, agents, k)
            result = IterationResult(
                k,
                float(totals.sum(1).mean()),
                totals.mean(0).tolist(),
                cfg.samples * (k + 1),
                time.perf_counter() - start,
                [a.end_iteration() for a in agents],
            )
            log.info("iteration %d team_return %.3f", k, result.team_return)
            if on_iteration is not None:
                on_iteration(result)
    finally:  # an error or a stop mid-run (Orphaned) must not leave the env open
        env.close()
    return agents
