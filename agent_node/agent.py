"""Everything private to one learner: networks, optimiser, random streams, rollout buffer.

`Agent` is transport-free. The agent process (`agent_node.process`) feeds it messages from the
bus; the in-process runner (`agent_node.inprocess`) feeds it a BatchedEnv directly. Both call
the same methods in the same order, so both compute the same parameters.

Three roles share the class:
- `matrpo`: agent q, N heads on its own observation, acts with head q, ADMM consensus;
- `independent`: agent q, one head (its own action) on its own observation, plain TRPO;
- `centralized`: one learner, N heads on the concatenated observations, the team reward,
  plain TRPO, acts with every head.
"""

from __future__ import annotations

import math
import pickle
import random
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from agent_node.advantages import centre, flatten_time_major, gae
from agent_node.critic_fit import adam_step, linear_layers, value_loss_and_grads
from agent_node.features import History, push
from agent_node.fisher import make_fisher_vector_product, mean_kl
from agent_node.learner import MatrpoLearner
from agent_node.log_ratio import log_ratios, make_weighted_jacobian_transpose
from agent_node.policy import (
    Critic,
    check_action_spaces,
    flat_params,
    head_params,
    make_policy,
    sample_actions,
    set_flat_params,
)
from agent_node.trpo import TRPOStep, TrustRegionProblem, trpo_step
from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig
from run_contract.options import HistoryKind
from run_contract.roles import Mode
from run_contract.rundir import atomic_write
from run_contract.spaces import ActionSpace
from topology import Edge

N_ACTIONS = 5
"""{stay, left, right, down, up} in both particle tasks (the default of every agent)."""


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers (run seed, agent id, purpose...), stable across processes."""
    return int(np.random.SeedSequence(list(parts)).generate_state(2, np.uint64)[0] >> np.uint64(1))


SEED_INIT, SEED_ACT, SEED_CRITIC = 1, 2, 3


def action_spaces_of(
    n_agents: int,
    n_actions: Sequence[int] | None = None,
    action_spaces: Sequence[ActionSpace] | None = None,
) -> tuple[ActionSpace, ...]:
    """Every agent's action space from `Agent`'s arguments: the spaces themselves, or Discrete
    spaces of `n_actions` (None: N_ACTIONS each). Refuses both given, a count other than N,
    a mix of Discrete and Box spaces, and Box spaces of different sizes."""
    if action_spaces is not None and n_actions is not None:
        raise ValueError("pass n_actions or action_spaces, not both")
    if action_spaces is None:
        counts = [N_ACTIONS] * n_agents if n_actions is None else list(n_actions)
        if len(counts) != n_agents:
            raise ValueError(f"need {n_agents} action counts, got {len(counts)}")
        return tuple(ActionSpace.discrete(c) for c in counts)
    spaces = tuple(action_spaces)
    if len(spaces) != n_agents:
        raise ValueError(f"need {n_agents} action spaces, got {len(spaces)}")
    check_action_spaces(spaces)  # over all agents, also those the policy does not model
    return spaces


def solve_trust_region(problem: TrustRegionProblem, cfg: UpdateConfig) -> TRPOStep:
    """`trpo_step` on `problem` with the bound, CG budget and line search of `cfg`."""
    return trpo_step(
        theta_old=problem.theta,
        grad=problem.grad,
        fvp=problem.fvp,
        surrogate=problem.surrogate,
        kl=problem.kl,
        max_kl=cfg.max_kl,
        cg_iters=cfg.cg_iters,
        cg_tol=cfg.cg_tol,
        shrink=cfg.line_search_shrink,
        max_backtracks=cfg.line_search_backtracks,
        kl_estimate=cfg.trpo_kl_estimate,
    )


class Rollout:
    """Per-step records of one iteration: T steps of B episodes, laid out (T, B, ...)."""

    def __init__(self) -> None:
        self.obs: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.rewards: list[np.ndarray] = []
        self.terminated: list[np.ndarray] = []
        self.ends: list[np.ndarray] = []
        self.next_obs: list[np.ndarray] = []

    def add(
        self,
        obs: np.ndarray,
        joint_action: np.ndarray,
        reward: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        next_obs: np.ndarray,
    ) -> None:
        """Record step t: o_t (B, obs), a_t (B, N) int64 (Discrete actions) or (B, N, d) float32
        (Box actions), r_t (B,), flags (B,), o_{t+1} before reset."""
        self.obs.append(obs)
        self.actions.append(joint_action)
        self.rewards.append(reward)
        self.terminated.append(terminated)
        self.ends.append(np.logical_or(terminated, truncated))
        self.next_obs.append(next_obs)

    def __len__(self) -> int:
        return len(self.obs)


class Agent:
    """One learner's private state and its per-iteration steps.

    Args:
        role: 'matrpo', 'independent' or 'centralized'.
        agent_id: q (0 for the centralized learner).
        obs_dim: size of the observation this learner sees (its raw learner input; the
            networks take the features of `network.policy_history` / `critic.history` on it).
        n_agents: N.
        seed: the run seed.
        update, critic, network: hyperparameters.
        n_actions: every agent's number of discrete actions, in agent order (None: N_ACTIONS
            each, unless `action_spaces` is given).
        action_spaces: every agent's action space, in agent order, instead of `n_actions`:
            Discrete spaces give categorical heads, Box spaces diagonal Gaussian heads
            (`agent_node.heads`; initial log σ `network.log_std_init`). All agents must be
            of one kind, and Box agents of one size d; joint actions are then float32
            (B, N, d) arrays (`act` returns (b, len(act_heads), d)).
    """

    def __init__(
        self,
        role: Mode | str,
        agent_id: int,
        obs_dim: int,
        n_agents: int,
        seed: int,
        update: UpdateConfig,
        critic: CriticConfig,
        network: NetworkConfig,
        n_actions: Sequence[int] | None = None,
        action_spaces: Sequence[ActionSpace] | None = None,
    ) -> None:
        role = Mode(role)  # a ValueError names an unknown role
        self.role, self.q, self.n_agents = role, agent_id, n_agents
        self.update_cfg, self.critic_cfg = update, critic
        # which columns of the joint action the policy models, and which heads it acts with
        self.action_columns = role.action_columns(agent_id, n_agents)
        self.act_heads = role.act_heads(agent_id, n_agents)
        # input features from the learner's own observation stream (agent_node.features)
        self.policy_history = History(network.policy_history, network.policy_history_frames)
        self.critic_history = History(critic.history, critic.history_frames)
        spaces = action_spaces_of(n_agents, n_actions, action_spaces)
        self.action_spaces = spaces
        """every agent's action space, in agent order."""
        torch.manual_seed(derive_seed(seed, agent_id, SEED_INIT))
        self.policy = make_policy(
            self.policy_history.dim(obs_dim),
            [spaces[c] for c in self.action_columns],
            network.hidden,
            network.log_std_init,
        )
        self.critic = Critic(self.critic_history.dim(obs_dim), network.hidden)
        self.optimizer = torch.optim.Adam(self.critic.parameters(), lr=critic.lr)
        self.act_gen = torch.Generator().manual_seed(derive_seed(seed, agent_id, SEED_ACT))
        self.critic_gen = torch.Generator().manual_seed(derive_seed(seed, agent_id, SEED_CRITIC))
        self.theta = flat_params(self.policy)
        self.iteration = 0
        self.rollout = Rollout()
        self._batch: dict[str, Tensor] = {}
        self._act_frames: np.ndarray | None = None
        """(B, m, obs_dim): per episode row, the policy's history buffer while acting."""
        self._act_seen = np.zeros(0, dtype=bool)
        """(B,): the rows whose episode `_act_frames` holds."""
        self.stats: dict[str, float] = {}
        """this iteration's metrics (names and meanings: docs/metrics.md)."""

    # ------------------------------------------------------------------ acting

    def policy_input(
        self, obs: np.ndarray, first: np.ndarray | None = None, offset: int = 0
    ) -> np.ndarray:
        """The policy's input for b episodes of a rollout step, advancing their history.

        obs: (b, obs_dim), the learner input of episode rows offset .. offset + b − 1 of the B;
        first: (b,) bool, True where obs is the first observation of its episode (step 0 of
        the iteration, or the previous step ended the row's episode); required unless
        `policy_history` is 'none'. Returns (b, policy input size): obs itself for 'none'.
        Rows are independent, so acting on chunks of the B episodes in turn gives the rows of
        acting on all B at once, and the features `prepare` computes from the rollout."""
        h = self.policy_history
        if h.kind is HistoryKind.NONE:
            return obs
        if first is None:
            raise ValueError(f"policy_history '{h.kind}': pass first= (episode starts)")
        first = np.asarray(first, dtype=bool)
        b, stop = obs.shape[0], offset + obs.shape[0]
        if first.shape != (b,):
            raise ValueError(f"first must have shape ({b},), got {first.shape}")
        if self._act_frames is None or self._act_frames.shape[0] < stop:
            grown = np.zeros((stop, h.n_frames, obs.shape[1]), dtype=obs.dtype)
            seen = np.zeros(stop, dtype=bool)
            if self._act_frames is not None:
                grown[: self._act_frames.shape[0]] = self._act_frames
                seen[: self._act_seen.shape[0]] = self._act_seen
            self._act_frames, self._act_seen = grown, seen
        unknown = ~first & ~self._act_seen[offset:stop]
        if unknown.any():
            raise RuntimeError(
                f"episode rows {(np.flatnonzero(unknown) + offset).tolist()} continue an "
                "episode whose earlier observations this learner has not acted on"
            )
        frames = push(self._act_frames[offset:stop], obs, first)
        self._act_frames[offset:stop] = frames
        self._act_seen[offset:stop] = True
        return h.features(frames)

    def act(self, obs: np.ndarray, first: np.ndarray | None = None, offset: int = 0) -> np.ndarray:
        """Sample actions for b parallel episodes: obs (b, obs_dim) → (b, len(act_heads)) int64
        (Discrete actions) or (b, len(act_heads), d) float32 unclipped Gaussian samples (Box
        actions: the environment clips them to the box).

        first, offset: which episodes these are, for the policy's history (`policy_input`)."""
        obs_t = torch.from_numpy(self.policy_input(obs, first, offset))
        acts = sample_actions(self.policy, self.theta, obs_t, self.act_heads, self.act_gen)
        return acts.numpy().astype(self.policy.family.numpy_dtype)

    # ------------------------------------------------------------------ advantages

    def prepare(self) -> float:
        """Values, GAE and centring from the rollout; returns Σ(centred Â)² for the scale."""
        r = self.rollout
        if not len(r):
            raise RuntimeError("prepare() called with an empty rollout")
        raw, ends = np.stack(r.obs), np.stack(r.ends)  # (T, B, obs), (T, B)
        # each network's features; 'none' keeps the raw arrays (the paper's o_t)
        obs = torch.from_numpy(self.policy_history.rollout(raw, ends)[0])
        critic_obs, critic_next = self.critic_history.rollout(raw, ends, np.stack(r.next_obs))
        critic_obs, critic_next = torch.from_numpy(critic_obs), torch.from_numpy(critic_next)
        with torch.no_grad():
            values, next_values = self.critic(critic_obs), self.critic(critic_next)
        adv, targets = gae(
            torch.from_numpy(np.stack(r.rewards)),
            values,
            next_values,
            torch.from_numpy(np.stack(r.terminated)),
            torch.from_numpy(ends),
            self.critic_cfg.gamma,
            self.critic_cfg.gae_lambda,
        )
        # (T, B, N) int64 or (T, B, N, d) float32 → the modelled agents' columns
        actions = torch.from_numpy(np.stack(r.actions))[:, :, self.action_columns]
        centred, sum_squares = centre(flatten_time_major(adv))
        self._batch = {
            "obs": flatten_time_major(obs),  # the policy's input
            "critic_obs": flatten_time_major(critic_obs),
            "actions": flatten_time_major(actions),
            "adv": centred,
            "targets": flatten_time_major(targets),
        }
        self.stats["rollout/own_return"] = float(np.stack(r.rewards).sum(0).mean())
        return sum_squares

    def set_scale(self, scale: float) -> None:
        """Divide the centred advantages by the (common or own) scale factor."""
        if not scale > 0:
            raise ValueError(f"advantage scale must be positive, got {scale}")
        self._batch["adv"] = self._batch["adv"] / scale

    def batch_advantages(self) -> Tensor:
        """(M,) this iteration's centred, scaled advantages (a copy)."""
        return self._batch["adv"].clone()

    def replace_advantages(self, adv: Tensor) -> None:
        """Step on other advantages (M,), e.g. the team-advantage diagnostic reference."""
        if adv.shape != self._batch["adv"].shape:
            raise ValueError(
                f"expected advantages {tuple(self._batch['adv'].shape)}, got {tuple(adv.shape)}"
            )
        self._batch["adv"] = adv.clone()

    # ------------------------------------------------------------------ critic

    def fit_critic(self) -> float:
        """Adam on ½(V(o) − target)² over minibatches; returns the last epoch's mean loss.
        Each step is `critic_fit`'s: the same arithmetic as loss.backward() and Adam.step()."""
        cfg, batch = self.critic_cfg, self._batch
        obs, targets = batch["critic_obs"], batch["targets"]
        n = obs.shape[0]
        mean_loss = float("nan")
        layers = linear_layers(self.critic.body)
        params = [t for layer in layers for t in (layer.weight, layer.bias)]
        with torch.no_grad():  # the gradients are computed by hand, bit-identical to autograd
            for _ in range(cfg.epochs):
                order = torch.randperm(n, generator=self.critic_gen)
                total = 0.0
                for start in range(0, n, cfg.minibatch):
                    idx = order[start : start + cfg.minibatch]
                    loss, grads = value_loss_and_grads(layers, obs[idx], targets[idx])
                    adam_step(self.optimizer, params, grads)
                    total += loss.item() * idx.numel()
                mean_loss = total / n
        self.stats["critic/loss"] = float(mean_loss)
        return mean_loss

    # ------------------------------------------------------------------ policy update

    def learner(self, links: Sequence[Edge], update: UpdateConfig | None = None) -> MatrpoLearner:
        """The ADMM solver for this iteration (MATRPO role); `update` overrides the agent's
        update config (benchmarks and tests compare settings on the same samples)."""
        b = self._batch
        return MatrpoLearner(
            self.q,
            self.policy,
            self.theta,
            b["obs"],
            b["actions"],
            b["adv"],
            links,
            update or self.update_cfg,
        )

    def finish_admm(self, learner: MatrpoLearner) -> None:
        """Adopt the learner's final θ and record the iteration's ADMM metrics."""
        hist = learner.history
        theta = learner.finalize()
        self.stats["trpo/kl"] = learner.kl(theta)
        self.stats["trpo/acting_kl"] = learner.acting_kl(theta)
        if learner.cfg.final_line_search:
            self.stats["admm/final_fraction"] = learner.final_fraction
        self.stats["admm/activations"] = float(len(hist))
        self.stats["admm/primal_steps"] = float(learner.primal_steps)
        if hist:
            self.stats["admm/residual_first"] = hist[0].residual
            self.stats["admm/residual_last"] = hist[-1].residual
            if math.isfinite(hist[-1].cg_residual):  # unknown after a capped Gauss-Newton solve
                self.stats["cg/residual"] = hist[-1].cg_residual
            self.stats["cg/iterations"] = float(np.mean([h.cg_iterations for h in hist]))
            self.stats["admm/guard_fraction"] = float(np.mean([h.guard_fraction for h in hist]))
            self.stats["admm/on_boundary"] = float(np.mean([h.on_boundary for h in hist]))
        self.theta = learner.theta.clone()
        set_flat_params(self.policy, self.theta)

    def trust_region_problem(self) -> TrustRegionProblem:
        """This learner's TRPO problem on its batch at θ (independent and centralized roles):
        its own heads, its advantages."""
        cfg, b = self.update_cfg, self._batch
        obs, actions, adv = b["obs"], b["actions"], b["adv"]
        logp_old, jt = make_weighted_jacobian_transpose(
            self.policy, self.theta, obs, actions, cfg.closed_form_jacobians
        )
        grad = jt(adv.unsqueeze(0).expand_as(logp_old).contiguous())
        fvp = make_fisher_vector_product(
            self.policy,
            self.theta,
            obs,
            damping=cfg.cg_damping,
            stride=cfg.fisher_stride,
            closed_form=cfg.closed_form_jacobians,
        )
        with torch.no_grad():
            params_old = head_params(self.policy, self.theta, obs)

        def log_ratio(theta: Tensor) -> Tensor:
            return log_ratios(self.policy, theta, obs, actions, logp_old).sum(0)

        def kl(theta: Tensor) -> float:
            with torch.no_grad():
                return float(mean_kl(self.policy, theta, obs, params_old))

        return TrustRegionProblem(self.theta, grad, fvp, log_ratio, adv, kl)

    def trpo_update(self) -> None:
        """Plain TRPO on this learner's own heads (independent and centralized roles)."""
        problem = self.trust_region_problem()
        self.accept_step(solve_trust_region(problem, self.update_cfg))

    def accept_step(self, step: TRPOStep, kl: float | None = None) -> None:
        """Take a TRPO step's θ (of this learner's parameters) and record its metrics;
        `kl`: this policy's own KL, when the step was taken jointly with other policies
        (`inprocess.update_with_one_region`; else the step's)."""
        self.stats["trpo/kl"] = step.kl if kl is None else kl
        self.stats["trpo/improvement"] = step.improvement
        self.stats["trpo/step_fraction"] = step.fraction
        self.stats["cg/residual"] = step.cg_residual
        self.theta = step.theta.clone()
        set_flat_params(self.policy, self.theta)

    def end_iteration(self) -> dict[str, float]:
        """Close the iteration: return its metrics, with "iteration" (an int), and reset the
        buffer."""
        out = {"iteration": self.iteration, **self.stats}
        self.iteration += 1
        self.rollout = Rollout()
        self._batch = {}
        self._act_frames, self._act_seen = None, np.zeros(0, dtype=bool)
        self.stats = {}
        return out

    # ------------------------------------------------------------------ persistence

    def state_dict(self) -> dict:
        return {
            "iteration": self.iteration,
            "policy": self.policy.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "act_gen": self.act_gen.get_state(),
            "critic_gen": self.critic_gen.get_state(),
            # the agent draws only from its own generators; the global streams are saved too
            # so that a resumed process continues exactly even if some library draws from them
            "global_rng": {
                "torch": torch.get_rng_state(),
                "numpy": _numpy_state(),
                "python": random.getstate(),  # (3, 625 ints, None): plain data already
            },
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.act_gen.set_state(state["act_gen"])
        self.critic_gen.set_state(state["critic_gen"])
        rng = state.get("global_rng")  # absent in checkpoints of older versions
        if rng is not None:
            torch.set_rng_state(rng["torch"])
            _set_numpy_state(rng["numpy"])
            version, internal, gauss = rng["python"]
            random.setstate((version, tuple(internal), gauss))
        self.iteration = int(state["iteration"])
        self.theta = flat_params(self.policy)

    def save_checkpoint(self, path: Path) -> None:
        """Write the agent's state atomically: to a temporary file in the same directory,
        fsynced, then renamed over ``path``, so ``path`` is never half-written (a kill
        mid-write leaves only the temporary, which resuming removes). The file is 0600 and
        holds data only (see :func:`load_checkpoint`)."""
        state = self.state_dict()
        atomic_write(path, lambda f: torch.save(state, f))


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded as data (unreadable, or asks to run code)."""


def load_checkpoint(path: Path) -> dict:
    """A learner's state from checkpoint ``path``, read with ``torch.load(weights_only=True)``:
    only tensors, numbers, strings, None and containers of them, so a planted pickle that would
    import or call anything is refused before any of its code runs. Raises
    :class:`CheckpointError` naming the file (FileNotFoundError if there is none)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except (pickle.UnpicklingError, RuntimeError, OSError, EOFError, ValueError) as err:
        raise CheckpointError(
            f"refusing checkpoint {path}: not loadable as a data-only checkpoint "
            f"(torch.load weights_only=True: {_reason(err)})"
        ) from err
    if not isinstance(state, dict):
        raise CheckpointError(
            f"refusing checkpoint {path}: holds {type(state).__name__}, not a dict"
        )
    return state


def _reason(err: BaseException) -> str:
    """The specific line of a torch.load error (e.g. "unsupported GLOBAL posix.system"), not
    torch's general advice around it (which suggests weights_only=False)."""
    lines = [x.strip() for x in str(err).splitlines() if x.strip()]
    specific = [
        x for x in lines[1:] if not x.startswith(("Check the documentation", "Please file"))
    ]
    line = (specific or lines or [type(err).__name__])[-1]
    return line.split(" Please use ")[0]  # not its advice to allow-list the global


def _numpy_state() -> dict:
    """numpy's global MT19937 state as plain data (its key as an int64 tensor, no ndarray)."""
    name, key, pos, has_gauss, cached = np.random.get_state()
    return {
        "bit_generator": str(name),
        "key": torch.from_numpy(np.asarray(key, dtype=np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached),
    }


def _set_numpy_state(state: dict) -> None:
    """Restore exactly what :func:`_numpy_state` saved."""
    key = state["key"].numpy().astype(np.uint32)
    np.random.set_state(
        (state["bit_generator"], key, state["pos"], state["has_gauss"], state["cached_gaussian"])
    )


@contextmanager
def timed(agent: Agent, name: str) -> Iterator[None]:
    """Add the wall time of the block to the agent's metric `name` (seconds)."""
    start = time.perf_counter()
    try:
        yield
    finally:
        agent.stats[name] = agent.stats.get(name, 0.0) + time.perf_counter() - start
