"""The steps of a policy iteration that the in-process reference and the agent process share.

The multi-process run is proven equal to the in-process one (tests/integration), so whatever
both do with the same data is written once, here: building a learner, what it sees and acts
on, how a step's samples are recorded, and how advantages are scaled.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agent_node.advantages import common_scale
from agent_node.agent import Agent
from agent_node.secure_sum import fixed_total, from_fixed
from run_contract.config import RunConfig
from run_contract.options import AdvScale
from run_contract.spaces import ActionSpace


def run_obs_dims(cfg: RunConfig) -> list[int]:
    """Every agent's observation size in the run's task (no world is built)."""
    return [s.obs_dim for s in cfg.agent_spaces()]


def run_action_spaces(cfg: RunConfig) -> list[ActionSpace]:
    """Every agent's action space in the run's task (Discrete or Box; `Agent` refuses a mix)."""
    return [s.action for s in cfg.agent_spaces()]


def make_learner(cfg: RunConfig, q: int) -> Agent:
    """Learner q of the run: agent q's own, or the centralized learner on all observations."""
    dims = run_obs_dims(cfg)
    obs_dim = sum(dims) if cfg.mode.is_central else dims[q]
    return Agent(
        role=cfg.mode,
        agent_id=q,
        obs_dim=obs_dim,
        n_agents=cfg.agents,
        seed=cfg.seed,
        update=cfg.update,
        critic=cfg.critic,
        network=cfg.network,
        action_spaces=run_action_spaces(cfg),
    )


def make_learners(cfg: RunConfig) -> list[Agent]:
    """Every learner of the run, in id order."""
    return [make_learner(cfg, q) for q in cfg.mode.learner_ids(cfg.agents)]


def learner_input(agent: Agent, view_obs: Sequence[np.ndarray]) -> np.ndarray:
    """What the learner's networks take: its one view, or every view side by side.

    view_obs: per view of :meth:`Mode.views`, a (B, obs_dim_v) array."""
    return np.concatenate(view_obs, axis=1) if agent.role.is_central else view_obs[0]


def act_on(
    agent: Agent,
    view_obs: Sequence[np.ndarray],
    ended: np.ndarray | None = None,
    offset: int = 0,
) -> np.ndarray:
    """The learner's actions (b, len(act_heads)) for b episodes of one rollout step.

    view_obs: per view a (b, obs_dim_v) array of episode rows offset .. offset + b − 1 of the
    B; ended: (b,) bool, the previous step's terminated | truncated of those rows (its episode
    ended, so this observation is the next one's reset observation), or None at step 0 of the
    iteration (every episode was just reset). The policy's history starts anew at both."""
    first = np.ones(len(view_obs[0]), dtype=bool) if ended is None else np.asarray(ended, bool)
    return agent.act(learner_input(agent, view_obs), first=first, offset=offset)


def record_step(
    agent: Agent,
    view_obs: Sequence[np.ndarray],
    joint_actions: np.ndarray,
    view_rewards: Sequence[np.ndarray],
    view_terminated: Sequence[np.ndarray],
    view_truncated: Sequence[np.ndarray],
    view_final_obs: Sequence[np.ndarray],
) -> None:
    """Record one step of B episodes in the learner's rollout.

    view_obs, view_final_obs: per view a (B, obs_dim_v) array (the observation acted on, and
    the one after the step before any reset); joint_actions: (B, N) int64, or (B, N, d)
    float32 for Box actions; view_rewards,
    view_terminated, view_truncated: per view a (B,) float32 / bool array (a copy's episode
    ends for every agent at once, each agent terminated or truncated). The centralized
    learner is trained on the team reward, the sum over agents (in agent order), and its
    episode is terminal only where every agent's is: elsewhere the team value bootstraps."""
    if agent.role.is_central:
        reward = np.stack(view_rewards, axis=1).sum(1).astype(np.float32)
        terminated = np.stack(view_terminated, axis=1).all(axis=1)
        ended = np.stack(view_terminated, axis=1).any(axis=1) | np.stack(
            view_truncated, axis=1
        ).any(axis=1)
        truncated = ended & ~terminated
    else:
        reward, terminated, truncated = view_rewards[0], view_terminated[0], view_truncated[0]
    agent.rollout.add(
        learner_input(agent, view_obs),
        joint_actions,
        reward,
        terminated,
        truncated,
        learner_input(agent, view_final_obs),
    )


def scale_mode(cfg: RunConfig) -> AdvScale:
    """How advantages are scaled: MATRPO agents as configured; each baseline learner by its own
    std (the baselines have no team statistic to share)."""
    return cfg.critic.adv_scale if cfg.mode.runs_admm else AdvScale.OWN


def team_scale(total: int, n_agents: int, n_samples: int) -> float:
    """The team's advantage scale from the secure sum's fixed-point total of the N agents'
    Σ(centred Â)² over n_samples each (back to float64 once): what every agent process
    computes from the shares it gets."""
    return common_scale(from_fixed(total), n_agents * n_samples)


def pooled_scale(sums: Sequence[float], n_samples: int) -> float:
    """One scale for all agents from every agent's Σ(centred Â)², computed in one place
    (the in-process run): `team_scale` of the total the secure sum gives."""
    return team_scale(fixed_total(sums), len(sums), n_samples)


def needs_secure_sum(cfg: RunConfig) -> bool:
    """Whether the learners' advantage scale is the team's, summed securely over the bus."""
    return scale_mode(cfg) is AdvScale.POOLED and cfg.agents > 1


def own_scale(cfg: RunConfig, sum_squares: float, n_samples: int) -> float | None:
    """A learner's advantage scale from its own Σ(centred Â)² over n_samples alone: 1 for
    'none', its own std for 'own' (the baselines); None when it is the team's (`pooled_scale`
    of every learner's sum, `needs_secure_sum`)."""
    if scale_mode(cfg) is AdvScale.NONE:
        return 1.0
    if not needs_secure_sum(cfg):
        return common_scale(sum_squares, n_samples)
    return None


def advantage_scales(cfg: RunConfig, sums: Sequence[float], n_samples: int) -> list[float]:
    """One scale per learner from each learner's Σ(centred Â)² (the pooled one over all), as
    the agent processes get them."""
    own = [own_scale(cfg, s, n_samples) for s in sums]
    if all(scale is not None for scale in own):
        return own
    return [pooled_scale(sums, n_samples)] * len(sums)
