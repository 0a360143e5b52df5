"""One agent's private state during the ADMM phase of one policy iteration (Algorithm 1).

`MatrpoLearner` owns θ_old, the agent's samples and advantages, and the (z, y) of its incident
links. An activation of link e is split in two halves so that the transport can sit between
them: `activate(e)` does the primal step and returns the signed log-ratios r (N, M) to send;
`complete(e, r_other)` applies the link update with the neighbour's r. The same object is
driven by the in-process runner (`run_admm`) and by the agent process over the bus, which is
what makes the two compute identical results.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from agent_node.admm import (
    LinkStop,
    admm_primal_step,
    admm_weights,
    backtracking_guard,
    kl_line_search,
    link_residual,
    link_update,
    local_lagrangian,
    solve_trust_region,
)
from agent_node.cg import (
    CGResult,
    GaussNewtonRecycler,
    GaussNewtonSolve,
    KrylovRecycler,
    conjugate_gradient,
    gauss_newton_cg,
)
from agent_node.fisher import gauss_newton_product, head_mask, make_fisher_vector_product
from agent_node.linearised import LinearisedMLP, ScoreJacobian
from agent_node.log_ratio import AutogradJacobian
from agent_node.policy import HeadPolicy, head_params
from run_contract.hyperparameters import UpdateConfig
from run_contract.options import LinkValues, OtherHeads, PrimalStep
from topology import Edge, incidence_sign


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
    """`link_residual` of the two ends' r after the exchange (the same at both ends)."""
    solves: int = 1
    """linear solves of the primal step (> 1 only for primal = 'exact')."""
    stopped: bool = False
    """the link stopped after this activation (converged or stalled)."""


class MatrpoLearner:
    """Agent q's ADMM solver for one policy iteration.

    Args:
        agent: q.
        policy: the agent's factored policy (its parameters are not modified), with
            categorical or Gaussian heads (`agent_node.heads`).
        theta_old: (D,) parameters the samples were collected with.
        obs: (M, obs_dim) own observations; actions: (M, N) int64 joint actions of
            categorical heads or (M, N, d) float ones of Gaussian heads; adv: (M,) own
            (scaled) advantages; all in the common sample order m = t·B + b.
        links: the agent's incident links E(q), in a fixed order.
        cfg: update hyperparameters.
        warm_start: an optional (D,) initial CG guess (e.g. last iteration's final solution).

    With ``cfg.other_heads`` 'copies' the non-acting heads' log-ratios are free variables
    u (N, M) (row q unused) instead of network heads. Only the acting head is a policy, so
    only it is in the trust region (½xᵀH̄x ≤ δ/N over head q; at consensus uⁿ is agent n's
    own head n, inside agent n's region, and the joint KL is at most N·δ/N = δ, problem 7).
    The copies' part of (18) is −(1/M)wⁿᵀuⁿ + (c/2M)‖uⁿ‖² with c = |E(q)|β, minimised
    exactly by uⁿ = wⁿ/c (docs/algorithm.md).
    """

    def __init__(
        self,
        agent: int,
        policy: HeadPolicy,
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
        action_shape = policy.family.action_shape(n_samples, n_heads)
        if actions.shape != action_shape or adv.shape != (n_samples,):
            raise ValueError(
                f"expected actions {action_shape} and adv ({n_samples},), got "
                f"{tuple(actions.shape)} and {tuple(adv.shape)}"
            )
        self.agent, self.policy, self.cfg = agent, policy, cfg
        self.theta_old = theta_old.detach().clone()
        self.theta = self.theta_old.clone()
        self.obs, self.actions, self.adv = obs, actions, adv
        self.links = tuple(links)
        self._index = {e: k for k, e in enumerate(self.links)}
        self.signs = torch.tensor([incidence_sign(e, agent) for e in self.links], dtype=adv.dtype)
        self.copies = cfg.other_heads is OtherHeads.COPIES
        # the heads the network carries in the consensus and the trust region
        net_heads = [agent] if self.copies else None
        self._net_mask = head_mask(n_heads, net_heads)
        if self._net_mask is not None:
            self._net_mask = self._net_mask.to(adv.dtype)
        fisher = cfg.primal.uses_fisher
        self._jac: ScoreJacobian | AutogradJacobian
        if cfg.closed_form_jacobians:
            # one forward pass at θ_old serves V, Jx and G: the heads' scores δ_k per layer
            lin = LinearisedMLP(policy, self.theta_old, obs)
            self._jac = ScoreJacobian(lin, actions, net_heads)
            self.logp_old = policy.family.log_prob(lin.outputs, actions)
            params_old = lin.outputs
        else:
            self._jac = AutogradJacobian(policy, self.theta_old, obs, actions, net_heads)
            self.logp_old = self._jac.logp_old
            with torch.no_grad():
                params_old = head_params(policy, self.theta_old, obs)
        self._gvp = (
            gauss_newton_product(self._jac, cfg.gn_damping)
            if cfg.primal is PrimalStep.EXACT
            else None
        )
        self._step_image: Tensor | None = None
        """J x (|heads|, M) of the last primal step's x ('gauss_newton': from its solve)."""
        # θ ↦ (log π(aⁿ|o;θ) (N, M), per-head KL from θ_old (M, N)), old side precomputed
        self._evaluator = policy.family.evaluator(params_old, actions)
        self._fvp = (
            make_fisher_vector_product(
                policy,
                self.theta_old,
                obs,
                damping=cfg.cg_damping,
                stride=cfg.fisher_stride,
                closed_form=cfg.closed_form_jacobians,
                heads=net_heads,
            )
            if fisher
            else None
        )
        shape = (len(self.links), n_heads, n_samples)
        self.z = torch.zeros(shape, dtype=adv.dtype)
        self.y = torch.zeros(shape, dtype=adv.dtype)
        self.u = torch.zeros(n_heads, n_samples, dtype=adv.dtype)
        """the copies' log-ratios (N, M), row q unused; stays 0 with other_heads='network'."""
        self.solution = warm_start.clone() if warm_start is not None else None
        self._solution_image: Tensor | None = None
        """J of `solution` (|heads|, M) once a Gauss-Newton solve made it (a warm start from
        the previous iteration has none: its J was another θ_old's)."""
        self._recycler: KrylovRecycler | GaussNewtonRecycler | None = None
        if cfg.cg_recycle > 0 and cfg.primal is PrimalStep.FISHER:
            self._recycler = KrylovRecycler(cfg.cg_recycle)
        elif cfg.cg_recycle > 0 and cfg.primal is PrimalStep.GAUSS_NEWTON:
            self._recycler = GaussNewtonRecycler(cfg.cg_recycle, cfg.gn_damping)
        self._pending: dict[Edge, tuple[Tensor, ActivationStats]] = {}
        self._evaluated: list[tuple[Tensor, Tensor, float, float]] = []
        self._stops = {e: LinkStop(cfg.admm_tol, cfg.admm_patience) for e in self.links}
        self.history: list[ActivationStats] = []
        self.primal_steps = 0
        """primal steps taken (one per round the agent is active in, whatever its links)."""
        self.final_fraction = 1.0
        """the fraction of θ − θ_old that `finalize` kept (1: the final θ was inside δ/N)."""

    def _evaluate(self, theta: Tensor) -> tuple[Tensor, float, float]:
        """Exact log-ratios (N, M), mean KL and the acting head's KL at θ, one forward pass.

        The guard asks for the KL and the merit of the same candidate, and the previous θ's
        merit, then the accepted θ's log-ratios are sent: the last two θ are remembered
        (by identity) so each costs one forward pass. With copies, the KL is the acting
        head's (the network's other heads are never used) and rows n ≠ q of the log-ratios
        are the copies u.
        """
        for seen, *evaluation in self._evaluated:
            if seen is theta:
                return tuple(evaluation)
        with torch.no_grad():
            logp, per_head = self._evaluator(head_params(self.policy, theta, self.obs))
            lr = logp - self.logp_old  # (N, M); per_head (M, N)
            acting = float(per_head[:, self.agent].mean())
            if self.copies:
                kl = acting
                lr = self._with_copies(lr)
            else:
                kl = float(per_head.sum(-1).mean())
        self._evaluated = [*self._evaluated[-1:], (theta, lr, kl, acting)]
        return lr, kl, acting

    def acting_kl(self, theta: Tensor) -> float:
        """Exact mean KL at θ from θ_old of the acting head q alone (the policy that acts)."""
        return self._evaluate(theta)[2]

    def _with_copies(self, lr: Tensor) -> Tensor:
        """The network's row q, the copies u elsewhere."""
        mask = self._net_mask
        return lr * mask + self.u * (1.0 - mask)

    def _net_transpose(self, w: Tensor) -> Tensor:
        """V = (1/M) Σₙ Jⁿᵀwⁿ over the network's heads; w (N, M), rows of other heads ignored."""
        jac = self._jac
        return jac.vjp(w[list(jac.heads)]) / jac.n_samples

    def _linear_log_ratios(self, x: Tensor) -> Tensor:
        """Jⁿx (N, M) of the network's heads (rows of other heads 0: the copies fill them)."""
        return self._placed(self._jac.jvp(x))

    def _placed(self, image: Tensor) -> Tensor:
        """(N, M) with the network's heads' rows from `image` (|heads|, M), the others 0."""
        lr = torch.zeros_like(self.logp_old)
        with torch.no_grad():
            lr[list(self._jac.heads)] = image
        return lr

    def kl(self, theta: Tensor) -> float:
        """Exact mean KL at θ from θ_old of the factored policy (with copies: its acting head)."""
        return self._evaluate(theta)[1]

    def _merit(self, theta: Tensor) -> float:
        lr = self._evaluate(theta)[0]
        return local_lagrangian(self.adv, lr, self.y, self.z, self.signs, self.cfg.beta)

    def _fisher_solve(self, v: Tensor) -> CGResult:
        """H̄⁻¹V with the Fisher H̄ by CG, started from the recycled span, the previous solution
        or zero."""
        cfg, recycler = self.cfg, self._recycler
        guess = recycler.initial_guess(v) if recycler is not None else None
        x0, hx0 = guess if guess is not None else (self.solution if cfg.warm_start else None, None)
        solve = conjugate_gradient(
            self._fvp,
            v,
            cfg.primal_cg_iters,
            cfg.cg_tol,
            x0=x0,
            hx0=hx0,
            record=recycler.add if recycler is not None else None,
        )
        if recycler is not None:
            recycler.add(solve.x, solve.hx)
        self.solution = solve.x
        return solve

    def _gauss_newton_solve(self, w: Tensor) -> GaussNewtonSolve:
        """(G + εI)⁻¹V for V = (1/M) Σₙ Jⁿᵀwⁿ over the network's heads (`gauss_newton_cg`, V
        never formed), started from the recycled span, the previous solution or zero."""
        cfg, recycler, jac = self.cfg, self._recycler, self._jac
        wh = w[list(jac.heads)]
        guess = recycler.initial_guess(wh) if recycler is not None else None
        if guess is None and cfg.warm_start and self.solution is not None:
            image = self._solution_image
            guess = (self.solution, jac.jvp(self.solution) if image is None else image)
        x0, image0 = guess if guess is not None else (None, None)
        solve = gauss_newton_cg(
            jac.jvp,
            jac.vjp,
            wh,
            cfg.gn_damping,
            cfg.primal_cg_iters,
            cfg.cg_tol,
            x0=x0,
            image0=image0,
            record=recycler.add if recycler is not None else None,
        )
        if recycler is not None:
            recycler.add(solve.x, solve.image)
        self.solution, self._solution_image = solve.x, solve.image
        return solve

    def _primal(self, w: Tensor) -> tuple[Tensor, Tensor, CGResult | GaussNewtonSolve, bool, int]:
        """The primal step (x (D,), copies u (N, M), the last CG solve, on_boundary, solves)."""
        cfg, n_links = self.cfg, len(self.links)
        penalty = n_links * cfg.beta
        if self.copies:
            w_net = w * self._net_mask
            # the copies' part of (18), outside the trust region: minimised by wⁿ/c
            u = w * (1.0 - self._net_mask) / penalty
        else:
            w_net, u = w, self.u  # no copies: u stays zero
        if cfg.primal is PrimalStep.GAUSS_NEWTON:
            solve = self._gauss_newton_solve(w_net)
            # Vᵀs = (1/M) Σₙ wⁿ·Jⁿs, from the solve's image
            vs = float((w_net[list(self._jac.heads)] * solve.image).sum()) / self._jac.n_samples
            step = admm_primal_step(vs, solve.x, n_links, cfg.beta, cfg.max_kl)
            self._step_image = solve.image / step.scale
            return step.x, u, solve, step.on_boundary, 1
        v = self._net_transpose(w_net)
        if cfg.primal is PrimalStep.FISHER:
            solve = self._fisher_solve(v)
            step = admm_primal_step(
                float(torch.dot(v, solve.x)), solve.x, n_links, cfg.beta, cfg.max_kl
            )
            return step.x, u, solve, step.on_boundary, 1
        solves: list[CGResult] = []

        def solve_at(lam: float) -> tuple[Tensor, Tensor]:
            def matvec(p: Tensor) -> Tensor:
                return penalty * self._gvp(p) + (lam * self._fvp(p) if lam > 0 else 0.0)

            x0 = self.solution if cfg.warm_start else None
            res = conjugate_gradient(matvec, v, cfg.cg_iters, cfg.cg_tol, x0=x0)
            solves.append(res)
            self.solution = res.x
            return res.x, u

        def model_kl(xu: tuple[Tensor, Tensor]) -> float:
            return 0.5 * float(torch.dot(xu[0], self._fvp(xu[0])))

        tr = solve_trust_region(
            solve_at,
            model_kl,
            cfg.max_kl,
            penalty,
            cfg.tr_search_tol,
            cfg.tr_search_evals,
            scale=lambda xu, a: (a * xu[0], xu[1]),
        )
        x, u = tr.x
        return x, u, solves[-1], tr.on_boundary, tr.solves

    def active(self, edge: Edge) -> bool:
        """False once the link has converged or stalled (`LinkStop`); both ends agree."""
        return not self._stops[edge].stopped

    def activate(self, edge: Edge) -> Tensor:
        """Primal step for an activation of `edge` alone; returns r = C_e^q log Υ(θ^q) (N, M)."""
        return self.step((edge,))[edge]

    def step(self, edges: Sequence[Edge]) -> dict[Edge, Tensor]:
        """One primal step for a round in which `edges` (incident to q) are active; returns
        per edge the signed log-ratios r = C_e^q log Υ(θ^q) (N, M) to send on it."""
        if not edges:
            raise ValueError("a primal step needs at least one active link")
        for edge in edges:
            if edge not in self._index:
                raise KeyError(f"agent {self.agent} is not an endpoint of link {edge}")
            if edge in self._pending:
                raise RuntimeError(f"link {edge} activated twice without completing")
        cfg = self.cfg
        w = admm_weights(self.adv, self.y, self.z, self.signs, cfg.beta)
        x, u, solve, on_boundary, solves = self._primal(w)
        self.primal_steps += 1
        if cfg.guard:
            guarded = backtracking_guard(
                theta_old=self.theta_old,
                x=x,
                theta_prev=self.theta,
                merit=self._merit if cfg.guard_merit else None,
                kl=self.kl,
                max_kl=cfg.max_kl,
                kl_factor=cfg.guard_kl_factor,
                shrink=cfg.line_search_shrink,
                max_backtracks=cfg.guard_backtracks,
                keep_previous=cfg.guard_keeps_previous,
            )
            self.theta, fraction, kl = guarded.theta, guarded.fraction, guarded.kl
        else:
            # the KL is only logged: with the guard off it is not worth a forward pass here
            self.theta, fraction, kl = self.theta_old + x, 1.0, float("nan")
            self.u = u
        if cfg.link_values is LinkValues.EXACT:
            lr = self._evaluate(self.theta)[0]
        else:
            if self._step_image is not None and not cfg.guard:  # θ − θ_old is the step x
                lr = self._placed(self._step_image)
            else:
                lr = self._linear_log_ratios(self.theta - self.theta_old)
            if self.copies:
                lr = self._with_copies(lr)
        out = {}
        for edge in edges:
            r = incidence_sign(edge, self.agent) * lr
            stats = ActivationStats(
                edge, solve.residual, solve.iterations, on_boundary, fraction, kl, solves=solves
            )
            self._pending[edge] = (r, stats)
            out[edge] = r
        return out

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
        stats.residual = link_residual(r_own, r_other)
        stats.stopped = self._stops[edge].update(stats.residual)
        self.history.append(stats)
        return stats

    def finalize(self) -> Tensor:
        """The iteration's θ: with `final_line_search`, backtracked toward θ_old until its
        exact KL is at most final_kl_factor·δ/N (the trust region of problem 7 on the policy
        that acts; ADMM's intermediate θ are not constrained exactly). Returns θ (D,)."""
        cfg = self.cfg
        if cfg.final_line_search:
            self.theta, self.final_fraction, _ = kl_line_search(
                self.theta_old,
                self.theta - self.theta_old,
                self.kl,
                cfg.final_kl_factor * cfg.max_kl,
                cfg.line_search_shrink,
                cfg.line_search_backtracks,
            )
        return self.theta


def run_admm(
    learners: Mapping[int, MatrpoLearner], rounds: Sequence[Sequence[Edge]]
) -> list[list[ActivationStats]]:
    """Drive all agents' learners through a schedule in one process.

    In each round every agent with active links among the round's takes one primal step with
    them (`MatrpoLearner.step`), then both ends of every such link swap r and complete it:
    exactly what each agent process does over the bus (`agent_node.process`). Links that
    have stopped (`MatrpoLearner.active`) sit the round out. Returns, per round, the stats
    of every endpoint.
    """
    out: list[list[ActivationStats]] = []
    for edges in rounds:
        live = [e for e in edges if learners[e[0]].active(e)]
        by_agent: dict[int, list[Edge]] = {}
        for edge in live:
            for q in edge:
                by_agent.setdefault(q, []).append(edge)
        sent = {q: learners[q].step(mine) for q, mine in sorted(by_agent.items())}
        stats: list[ActivationStats] = []
        for i, j in live:
            stats += [
                learners[i].complete((i, j), sent[j][(i, j)]),
                learners[j].complete((i, j), sent[i][(i, j)]),
            ]
        out.append(stats)
    return out
