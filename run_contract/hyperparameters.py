"""Hyperparameters of one agent's learning, one frozen dataclass per concern.

Defaults follow the paper's Table I for Cooperative Navigation N = 3 and, where the paper is
silent, the authors' public code (where this project departs from them: docs/algorithm.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from run_contract.options import AdvScale, HistoryKind, LinkValues, OtherHeads, PrimalStep, option

PAPER_STEP = {
    "primal": "fisher",
    "other_heads": "network",
    "guard": True,
    "final_line_search": False,
    "cg_recycle": 0,
    "primal_cg_iters": 10,
    "link_values": "exact",
    "admm_tol": 0.0,
    "admm_patience": 0,
}
"""The UpdateConfig fields of the ADMM step as the paper derives it and this project's first
default computed it (with RunConfig.schedule = 'cyclic'): `dataclasses.replace(UpdateConfig(),
**PAPER_STEP)`; results/admm_variants/ compares it with today's defaults."""


@dataclass(frozen=True)
class UpdateConfig:
    """The policy update: trust region, ADMM consensus, conjugate gradient, guards."""

    max_kl: float = 0.003
    """δ/N: each agent's KL bound (the joint policy's bound δ split over N agents, eq. 7)."""
    beta: float = 1.0
    """β: ADMM penalty parameter (eq. 11)."""
    admm_activations: int = 100
    """K: ADMM rounds per policy iteration (the paper's 'ADMM iter.')."""
    cg_iters: int = 10
    """conjugate-gradient iterations per solve (an upper bound) of the TRPO baselines' step and
    of each inner solve of the 'exact' primal step."""
    primal_cg_iters: int = 1
    """conjugate-gradient iterations (an upper bound, after the recycled start) per solve of an
    ADMM primal step ('exact', a check, solves to cg_iters instead). Measured
    (results/admm_variants, nav N=3, 5 seeds): 1 and 2 end above 10 (−185.3 ± 15.8 and
    −187.4 ± 9.8 against −208.0 ± 13.7), at a fraction of the cost: a truncated solve keeps
    the step in the directions the samples determine well; 1 with linear link values makes
    a 'gauss_newton' primal step one VJP and one JVP (`cg.gauss_newton_cg`). A config saved
    before this field
    existed loads with its cg_iters here (RunConfig.from_dict)."""
    cg_tol: float = 0.02
    """stop CG once the relative residual ‖b − Hx‖/‖b‖ is below this (warm-started solves often
    need 2–4 iterations; measured: 0.02 instead of 1e-10 left the end-of-ADMM residual and KL
    unchanged within noise, nav N=3, M=10k). A 'gauss_newton' primal step with
    primal_cg_iters = 1 from a recycled or warm start does not test it (`cg.gauss_newton_cg`)."""
    cg_damping: float = 0.1
    """multiple of the identity added to the Fisher matrix. The authors' 1e-2 with a stride-5
    Fisher let the exact KL of the step overshoot δ/N by 1.5–4× (measured, nav N=3, M=10k);
    0.1 keeps it within the guard's bound."""
    fisher_stride: int = 5
    """use every k-th sample in Fisher-vector products."""
    closed_form_jacobians: bool = True
    """V, Jx and Fisher products by closed-form JVP/VJP of the MLP at θ_old (LinearisedMLP);
    False uses torch.func through the module (same results, slower)."""
    warm_start: bool = True
    """start each CG solve from the agent's previous solution."""
    cg_recycle: int = 40
    """> 0: start each CG solve of the 'gauss_newton' and 'fisher' primal steps from the
    Galerkin projection onto the last `cg_recycle` CG directions and solutions of this
    iteration (same H̄ for every activation; supersedes `warm_start` once a first solve has
    run; `cg.GaussNewtonRecycler`, `cg.KrylovRecycler`); 0 = off."""
    link_values: LinkValues = LinkValues.LINEAR
    """'linear': r = Jx, the paper's model of the log-ratio (eqs. 17/19), from the
    'gauss_newton' solve's own products (no product of its own; with `guard`, or another
    primal step: one JVP);
    'exact': the exact log-ratio at the new θ (one forward pass per step). Measured
    (results/admm_variants, 5 seeds): −184.7 ± 15.0 linear against −185.3 ± 15.8 exact, both
    with one CG iteration."""
    guard: bool = False
    """backtrack the ADMM step when its exact KL or merit is worse (docs/algorithm.md,
    "Backtracking guard")."""
    guard_merit: bool = True
    """the guard also requires the exact local augmented Lagrangian not to get worse. Costs a
    forward pass per try; measured on nav N=3 (M=10k) it rejected about half of the
    high-advantage agent's steps without changing the end-of-ADMM residual, but on the tiny
    consensus test ADMM does not converge without it."""
    guard_kl_factor: float = 1.5
    """the guard accepts KL ≤ guard_kl_factor·δ/N."""
    guard_backtracks: int = 3
    """maximum backtracks of the ADMM guard before it keeps the previous θ."""
    guard_keeps_previous: bool = False
    """True: when the merit rejects every try, the guard keeps the previous θ (the first
    default's behaviour, which froze ADMM while y integrated; for reproducing results made
    with it). False: it takes the first try inside the KL."""
    line_search_shrink: float = 0.5
    """step fraction multiplier per backtrack (ADMM guard and TRPO line search)."""
    line_search_backtracks: int = 10
    """maximum backtracks of the TRPO line search (baselines, and `final_line_search`)."""
    trpo_kl_estimate: bool = False
    """baselines' TRPO line search: after a full step outside the KL bound, try the quadratic
    estimate of the fraction that reaches it (as MATRPO's final line search does) before
    halving. False: halving only (Schulman et al.; every committed baseline)."""
    primal: PrimalStep = PrimalStep.GAUSS_NEWTON
    """the primal step's H̄ (problem 28): 'fisher': the stride-sampled Fisher + cg_damping·I
    in the closed form of eqs. 33–37 (exact only if H̄ = G); 'gauss_newton': H̄ = G + gn_damping·I
    with G = (1/M) Σₙ JⁿᵀJⁿ (eq. 32), where the closed form is exact; 'exact': H̄ the Fisher, the
    penalty's G, (λH̄ + |E(q)|βG)x = V with λ found by a 1-D search on the KL boundary."""
    gn_damping: float = 1e-3
    """ε of H̄ = G + εI in the 'gauss_newton' and 'exact' primal steps (G is rank ≤ N·M)."""
    other_heads: OtherHeads = OtherHeads.COPIES
    """'network': the N heads are network heads (the paper); 'copies': only the acting head
    is a network head, the others' log-ratios are free per-sample variables (docs/algorithm.md)."""
    final_line_search: bool = True
    """after the last activation, backtrack θ toward θ_old until its exact KL is at most
    final_kl_factor·δ/N (TRPO's line search on the KL alone)."""
    final_kl_factor: float = 1.0
    """the final line search accepts KL ≤ final_kl_factor·δ/N."""
    admm_tol: float = 0.05
    """a link stops once its symmetric residual (`agent_node.admm.link_residual`) is at most
    this; 0 = never early."""
    admm_patience: int = 5
    """a link stops once its residual has not reached a new minimum for this many of its
    activations; 0 = off. Both ends compute the same residuals, so both stop together."""
    tr_search_tol: float = 0.05
    """'exact' primal: accept λ when the model KL is within this relative distance of δ/N."""
    tr_search_evals: int = 8
    """'exact' primal: most linear solves per activation in the search for λ."""

    def __post_init__(self) -> None:
        bad = []
        kinds: dict[str, type[StrEnum]] = {
            "primal": PrimalStep,
            "other_heads": OtherHeads,
            "link_values": LinkValues,
        }
        for name, kind in kinds.items():  # "fisher" -> PrimalStep.FISHER
            try:
                object.__setattr__(self, name, option(kind, getattr(self, name), name))
            except ValueError as err:
                bad.append(str(err))  # names the field and its allowed values
        checks = {
            "max_kl": self.max_kl > 0,
            "beta": self.beta > 0,
            "admm_activations": self.admm_activations >= 0,
            "cg_iters": self.cg_iters >= 1,
            "primal_cg_iters": self.primal_cg_iters >= 1,
            "cg_recycle": self.cg_recycle >= 0,
            "cg_damping": self.cg_damping >= 0,
            "fisher_stride": self.fisher_stride >= 1,
            "guard_kl_factor": self.guard_kl_factor >= 1,
            "line_search_shrink": 0 < self.line_search_shrink < 1,
            "line_search_backtracks": self.line_search_backtracks >= 1,
            "guard_backtracks": self.guard_backtracks >= 1,
            "gn_damping": self.gn_damping > 0,
            "final_kl_factor": self.final_kl_factor >= 1,
            "admm_tol": self.admm_tol >= 0,
            "admm_patience": self.admm_patience >= 0,
            "tr_search_tol": 0 < self.tr_search_tol < 1,
            "tr_search_evals": self.tr_search_evals >= 2,
        }
        bad += [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid UpdateConfig fields: {'; '.join(bad)} ({self})")
        if self.guard and self.other_heads is OtherHeads.COPIES:
            raise ValueError(
                "the ADMM guard backtracks network parameters only: use guard=False "
                "(and final_line_search=True) with other_heads='copies'"
            )


@dataclass(frozen=True)
class CriticConfig:
    """Fitting the private critic V^q(o^q) and estimating advantages."""

    gamma: float = 0.995
    """discount γ."""
    gae_lambda: float = 0.95
    """GAE λ (eq. 15)."""
    lr: float = 3e-4
    """Adam learning rate."""
    epochs: int = 3
    """passes over the iteration's samples."""
    minibatch: int = 64
    """samples per Adam step."""
    adv_scale: AdvScale = AdvScale.POOLED
    """'pooled': one std over all agents (team-consistent); 'none': centre only; 'own': per-agent
    std (re-weights the team objective; kept for comparison)."""
    history: HistoryKind = HistoryKind.NONE
    """the critic's input (fitted, and evaluated for GAE): 'none' o_t (the paper); 'diff'
    [o_t, o_t − o_{t−1}]; 'stack' the last `history_frames` observations; within an episode,
    from the learner's own observations only (agent_node/features.py)."""
    history_frames: int = 4
    """k: observations the critic's 'stack' history concatenates (>= 2; others ignore it)."""

    def __post_init__(self) -> None:
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1):
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1 ({self})")
        if self.lr <= 0 or self.epochs < 0 or self.minibatch < 1:
            raise ValueError(f"need lr > 0, epochs >= 0, minibatch >= 1 ({self})")
        object.__setattr__(self, "adv_scale", option(AdvScale, self.adv_scale, "adv_scale"))
        object.__setattr__(self, "history", option(HistoryKind, self.history, "history"))
        if self.history_frames < 2:
            raise ValueError(f"need history_frames >= 2, got {self.history_frames}")


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the policy and critic networks."""

    hidden: tuple[int, ...] = field(default=(128, 128))
    """hidden layer widths (SELU units)."""
    policy_history: HistoryKind = HistoryKind.NONE
    """the policy's input, kinds as CriticConfig.history. Here and not in CriticConfig: it
    changes what the agent acts on (its rollout, a trained team's interface in matrpo-render)
    and every quantity of the policy update, not only the advantage estimate; like `hidden`
    it is part of the policy network's definition."""
    policy_history_frames: int = 4
    """k: observations the policy's 'stack' history concatenates (>= 2; others ignore it)."""
    log_std_init: float = -0.5
    """initial log σ of every entry of a Gaussian policy head (Box actions; a state-independent
    parameter of the policy, trained with it); unused for Discrete actions."""

    def __post_init__(self) -> None:
        kind = option(HistoryKind, self.policy_history, "policy_history")
        object.__setattr__(self, "policy_history", kind)
        if self.policy_history_frames < 2:
            raise ValueError(f"need policy_history_frames >= 2, got {self.policy_history_frames}")
