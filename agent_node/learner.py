"""One agent's private state during the ADMM phase of one policy iteration (Algorithm 1).

`MatrpoLearner` owns θ_old, the agent's samples and advantages, and the (z, y) of its incident
links. An activation of link e is split in two halves so that the transport can sit between
them: `activate(e)` does the primal step and returns the signed log-ratios r (N, M) to send;
`complete(e, r_other)` applies the link update with the neighbour's r. The same object is
driven by the in-process runner (`run_admm`) and by the agent process over the bus, which is
what makes the two compute identical results.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from agent_node.admm import (
    admm_primal_step,
    admm_weights,
    backtracking_guard,
    consensus_residual,
    link_update,
    local_lagrangian,
)
from agent_node.cg import CGResult, KrylovRecycler, conjugate_gradient
from agent_node.fisher import make_fisher_vector_product
from agent_node.linearised import LinearisedMLP
from agent_node.log_ratio import log_ratio_jvp, make_weighted_jacobian_transpose
from agent_node.policy import FactoredPolicy, head_logits
from run_contract.hyperparameters import UpdateConfig
from topology import Edge, incidence_sign

log = logging.getLogger("agent_node.learner")


@dataclass
class ActivationStats:
    """Diagnostics of one activation at one endpoint."""

    edge: Edge
    cg_residual: float
    cg_iterations: int
    on_boundary: bool
    guard_fraction: float
    kl: float
    """exact mean KL of the accepted θ (NaN when the guard is off: not computed)."""
    residual: float = float("nan")
    """‖r_own + r_other‖/‖r_own‖ after the exchange."""


class MatrpoLearner:
    """Agent q's ADMM solver for one policy iteration.

    Args:
        agent: q.
        policy: the agent's factored policy (its parameters are not modified).
        theta_old: (D,) parameters the samples were collected with.
        obs: (M, obs_dim) own observations; actions: (M, N) joint actions; adv: (M,) own
            (scaled) advantages; all in the common sample order m = t·B + b.
        links: the agent's incident links E(q), in a fixed order.
        cfg: update hyperparameters.
        warm_start: an optional (D,) initial CG guess (e.g. last iteration's final solution).
    """

    def __init__(
        self,
        agent: int,
        policy: FactoredPolicy,
        theta_old: Tensor,
        obs: Tensor,
        actions: Tensor,
        adv: Tensor,
        links: Sequence[Edge],
        cfg: UpdateConfig,
        warm_start: Tensor | None = None,
    ) -> None:
        if not links:
            raise ValueError(f"agent {agent} has no links; MATRPO needs a connected graph")
        n_heads, n_samples = policy.n_heads, obs.shape[0]
        if actions.shape != (n_samples, n_heads) or adv.shape != (n_samples,):
            raise ValueError(
                f"expected actions ({n_samples}, {n_heads}) and adv ({n_samples},), got "
                f"{tuple(actions.shape)} and {tuple(adv.shape)}"
            )
        self.agent, self.policy, self.cfg = agent, policy, cfg
        self.theta_old = theta_old.detach().clone()
        self.theta = self.theta_old.clone()
        self.obs, self.actions, self.adv = obs, actions, adv
        self.links = tuple(links)
        self._index = {e: k for k, e in enumerate(self.links)}
        self.signs = torch.tensor([incidence_sign(e, agent) for e in self.links], dtype=adv.dtype)
        self.logp_old, self._jt = make_weighted_jacobian_transpose(
            policy, self.theta_old, obs, actions, cfg.closed_form_jacobians
        )
        self._fvp = make_fisher_vector_product(
            policy,
            self.theta_old,
            obs,
            cfg.cg_damping,
            cfg.fisher_stride,
            cfg.closed_form_jacobians,
        )
        with torch.no_grad():
            self._logp_old_all = torch.log_softmax(head_logits(policy, self.theta_old, obs), -1)
            self._probs_old = self._logp_old_all.exp()
        self._action_index = actions.unsqueeze(-1)
        shape = (len(self.links), n_heads, n_samples)
        self.z = torch.zeros(shape, dtype=adv.dtype)
        self.y = torch.zeros(shape, dtype=adv.dtype)
        self.solution = warm_start.clone() if warm_start is not None else None
        self._recycler = KrylovRecycler(cfg.cg_recycle) if cfg.cg_recycle > 0 else None
        self._pending: dict[Edge, tuple[Tensor, ActivationStats]] = {}
        self._evaluated: list[tuple[Tensor, Tensor, float]] = []
        self._lin: LinearisedMLP | None = None
        self.history: list[ActivationStats] = []

    def _evaluate(self, theta: Tensor) -> tuple[Tensor, float]:
        """Exact log-ratios (N, M) and mean KL at θ from one forward pass.

        The guard asks for the KL and the merit of the same candidate, and the previous θ's
        merit, then the accepted θ's log-ratios are sent: the last two θ are remembered
        (by identity) so each costs one forward pass.
        """
        for seen, lr, kl in self._evaluated:
            if seen is theta:
                return lr, kl
        with torch.no_grad():
            logp = torch.log_softmax(head_logits(self.policy, theta, self.obs), dim=-1)
            lr = logp.gather(-1, self._action_index).squeeze(-1).T - self.logp_old
            kl = float((self._probs_old * (self._logp_old_all - logp)).sum((-1, -2)).mean())
        self._evaluated = [*self._evaluated[-1:], (theta, lr, kl)]
        return lr, kl

    def kl(self, theta: Tensor) -> float:
        """Exact mean KL of the factored policy at θ from θ_old."""
        return self._evaluate(theta)[1]

    def _merit(self, theta: Tensor) -> float:
        lr = self._evaluate(theta)[0]
        return local_lagrangian(self.adv, lr, self.y, self.z, self.signs, self.cfg.beta)

    def _solve(self, v: Tensor) -> CGResult:
        """H̄⁻¹V by CG, started from the recycled span, the previous solution or zero."""
        cfg, recycler = self.cfg, self._recycler
        guess = recycler.initial_guess(v) if recycler is not None else None
        if guess is None:
            guess = (self.solution if cfg.warm_start else None, None)
        x0, hx0 = guess
        record = recycler.add if recycler is not None else None
        solve = conjugate_gradient(
            self._fvp, v, cfg.cg_iters, cfg.cg_tol, x0=x0, hx0=hx0, record=record
        )
        if recycler is not None:
            recycler.add(solve.x, solve.hx)
        return solve

    def activate(self, edge: Edge) -> Tensor:
        """Primal step for an activation of `edge`; returns r = C_e^q log Υ(θ^q), (N, M)."""
        if edge not in self._index:
            raise KeyError(f"agent {self.agent} is not an endpoint of link {edge}")
        if edge in self._pending:
            raise RuntimeError(f"link {edge} activated twice without completing")
        cfg = self.cfg
        w = admm_weights(self.adv, self.y, self.z, self.signs, cfg.beta)
        v = self._jt(w)
        solve = self._solve(v)
        self.solution = solve.x
        step = admm_primal_step(v, solve.x, len(self.links), cfg.beta, cfg.max_kl)
        if cfg.guard:
            guarded = backtracking_guard(
                theta_old=self.theta_old,
                x=step.x,
                theta_prev=self.theta,
                merit=self._merit if cfg.guard_merit else None,
                kl=self.kl,
                max_kl=cfg.max_kl,
                kl_factor=cfg.guard_kl_factor,
                shrink=cfg.line_search_shrink,
                max_backtracks=cfg.guard_backtracks,
            )
            self.theta, fraction, kl = guarded.theta, guarded.fraction, guarded.kl
        else:
            # the KL is only logged: with the guard off it is not worth a forward pass here
            self.theta, fraction, kl = self.theta_old + step.x, 1.0, float("nan")
        if cfg.link_values == "exact":
            lr = self._evaluate(self.theta)[0]
        else:
            x = self.theta - self.theta_old
            with torch.no_grad():
                if self._lin is None:  # built once: the linearisation point is fixed
                    self._lin = LinearisedMLP(self.policy, self.theta_old, self.obs)
                lr = log_ratio_jvp(self._lin, self.actions, x)
        r = incidence_sign(edge, self.agent) * lr
        stats = ActivationStats(
            edge, solve.residual, solve.iterations, step.on_boundary, fraction, kl
        )
        self._pending[edge] = (r, stats)
        return r

    def complete(self, edge: Edge, r_other: Tensor) -> ActivationStats:
        """Link update (ν, z, y) of `edge` with the neighbour's signed log-ratios (N, M)."""
        if edge not in self._pending:
            raise RuntimeError(f"link {edge} completed without being activated")
        r_own, stats = self._pending.pop(edge)
        if r_other.shape != r_own.shape:
            raise ValueError(
                f"neighbour sent r of shape {tuple(r_other.shape)}, expected {tuple(r_own.shape)}"
            )
        k = self._index[edge]
        r_other = r_other.to(r_own.dtype)
        self.z[k], self.y[k] = link_update(self.y[k], r_own, r_other, self.cfg.beta)
        stats.residual = consensus_residual(r_own, r_other)
        self.history.append(stats)
        return stats


def run_admm(
    learners: Mapping[int, MatrpoLearner], rounds: Sequence[Sequence[Edge]]
) -> list[list[ActivationStats]]:
    """Drive all agents' learners through a schedule in one process.

    Each round's links are disjoint (one link, or a matching), so both endpoints of every
    link activate, swap r, and complete. Returns, per round, the stats of every endpoint.
    """
    out: list[list[ActivationStats]] = []
    for edges in rounds:
        stats: list[ActivationStats] = []
        for i, j in edges:
            r_i, r_j = learners[i].activate((i, j)), learners[j].activate((i, j))
            stats += [learners[i].complete((i, j), r_j), learners[j].complete((i, j), r_i)]
        out.append(stats)
    return out
