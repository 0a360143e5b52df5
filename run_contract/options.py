"""The configuration's options with several kinds, one type each instead of strings compared in
every package (as :class:`~run_contract.tasks.Task` and :class:`~run_contract.roles.Mode`).

Each is a ``str`` enum: ``config.json``, sweep manifests and command lines keep the plain
strings, a caller may still pass a string, and the config classes turn it into the member
(:func:`option`), so code compares members (``cfg.primal is PrimalStep.FISHER``) and a typo
fails when the config is made, not deep in an update.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TypeVar

E = TypeVar("E", bound=StrEnum)


def option(kind: type[E], value: object, name: str) -> E:
    """``value`` as a member of ``kind``; ValueError naming the field ``name`` and the allowed
    values otherwise (a member passes through, its string becomes it)."""
    try:
        return kind(value)
    except ValueError:
        allowed = ", ".join(repr(str(m)) for m in kind)
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}") from None


def choices(kind: type[StrEnum]) -> tuple[str, ...]:
    """The plain strings of ``kind``'s members, in order (argparse ``choices``, messages)."""
    return tuple(str(m) for m in kind)


class ScheduleKind(StrEnum):
    """Which links an ADMM round activates (topology.schedule.schedule)."""

    CYCLIC = "cyclic"
    """one link per round, in edge order."""
    RANDOM = "random"
    """one link per round, drawn with the paper's probabilities."""
    MATCHING = "matching"
    """the links of one colour class of an edge colouring per round (no agent on two)."""
    JACOBI = "jacobi"
    """every link every round: each agent steps once per round with all its links."""


class PrimalStep(StrEnum):
    """How the ADMM primal step's H̄ is chosen and solved (UpdateConfig.primal, problem 28)."""

    FISHER = "fisher"
    """the stride-sampled Fisher + damping in the closed form of eqs. 33–37."""
    GAUSS_NEWTON = "gauss_newton"
    """H̄ = G + εI, G the penalty's Gauss-Newton matrix (eq. 32): the closed form is exact."""
    EXACT = "exact"
    """H̄ the Fisher and the penalty's G, with the multiplier λ found on the KL boundary."""

    @property
    def uses_fisher(self) -> bool:
        """Whether the step needs Fisher-vector products of the trust region."""
        return self in (PrimalStep.FISHER, PrimalStep.EXACT)


class OtherHeads(StrEnum):
    """What carries the non-acting heads' log-ratios (UpdateConfig.other_heads)."""

    NETWORK = "network"
    """all N heads are network heads (the paper)."""
    COPIES = "copies"
    """only the acting head is a network head; the others are free per-sample variables."""


class LinkValues(StrEnum):
    """The log-ratio a primal step sends on its links (UpdateConfig.link_values)."""

    LINEAR = "linear"
    """r = Jx, the paper's linear model of the log-ratio (eqs. 17/19)."""
    EXACT = "exact"
    """the exact log-ratio at the new θ (one forward pass)."""


class AdvScale(StrEnum):
    """How a learner's advantages are scaled after centring (CriticConfig.adv_scale)."""

    POOLED = "pooled"
    """one std over all agents' advantages (a secure sum in MATRPO; team-consistent)."""
    NONE = "none"
    """centre only."""
    OWN = "own"
    """each learner's own std (the baselines; re-weights the team objective in MATRPO)."""


class HistoryKind(StrEnum):
    """A network's input from the learner's own observation stream (agent_node/features.py)."""

    NONE = "none"
    """o_t (the paper)."""
    DIFF = "diff"
    """[o_t, o_t − o_{t−1}]."""
    STACK = "stack"
    """the last k observations, newest first."""


class RewardMode(StrEnum):
    """Which rewards the environment gives (RunConfig.reward_mode)."""

    PAPER = "paper"
    """the private rewards of the paper's modified tasks."""
    SHARED = "shared"
    """mpe2's own shared reward."""


class EnvBackend(StrEnum):
    """What steps the B environment copies (RunConfig.env_backend)."""

    VECTOR = "vector"
    """numpy-vectorised copies of the paper's tasks (env_server/vector.py)."""
    MPE2 = "mpe2"
    """mpe2's own environments, one by one."""
