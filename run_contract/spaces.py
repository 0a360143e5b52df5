"""What each agent observes and does, as sizes: the part of an environment every process needs.

A learner builds its networks from its agent's :class:`AgentSpace` (observation size, action
space) and the other agents' action spaces, without loading the world. For the paper's tasks
the spaces follow from the task's parameters (:mod:`run_contract.sizes`); for an environment
brought by the user (``RunConfig.env``) the launcher builds one copy once, reads its spaces
(``env_server.inspect_env``) and writes them into ``config.json``, so agent processes on other
hosts need neither the environment's package nor its world.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np


class ActionKind(StrEnum):
    """How an agent acts: one of ``n`` choices, or a real vector in a box."""

    DISCRETE = "discrete"
    """an integer in 0 .. size − 1 (gymnasium ``Discrete(size)`` starting at 0)."""
    BOX = "box"
    """a float vector of ``size`` entries within [low, high] (gymnasium 1-D ``Box``)."""


@dataclass(frozen=True)
class ActionSpace:
    """One agent's action space."""

    kind: ActionKind
    """discrete or box."""
    size: int
    """number of choices (discrete) or of entries (box)."""
    low: tuple[float, ...] = ()
    """box: per-entry lower bound (empty for discrete)."""
    high: tuple[float, ...] = ()
    """box: per-entry upper bound (empty for discrete)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", ActionKind(self.kind))
        object.__setattr__(self, "low", tuple(float(x) for x in self.low))
        object.__setattr__(self, "high", tuple(float(x) for x in self.high))
        if self.kind is ActionKind.DISCRETE:
            if self.size < 2:
                raise ValueError(f"a discrete action space needs >= 2 actions, got {self.size}")
            if self.low or self.high:
                raise ValueError("a discrete action space has no bounds")
        else:
            if self.size < 1:
                raise ValueError(f"a box action space needs >= 1 entry, got {self.size}")
            if len(self.low) != self.size or len(self.high) != self.size:
                raise ValueError(f"a box of {self.size} entries needs {self.size} low/high bounds")
            if any(lo > hi for lo, hi in zip(self.low, self.high, strict=True)):
                raise ValueError(f"box bounds low {self.low} above high {self.high}")

    @classmethod
    def discrete(cls, n: int) -> ActionSpace:
        """``Discrete(n)``."""
        return cls(ActionKind.DISCRETE, n)

    @classmethod
    def box(cls, low: Any, high: Any) -> ActionSpace:
        """A 1-D box with these bounds."""
        low, high = tuple(low), tuple(high)
        return cls(ActionKind.BOX, len(low), low, high)

    @property
    def is_discrete(self) -> bool:
        """Whether actions are integers."""
        return self.kind is ActionKind.DISCRETE


@dataclass(frozen=True)
class AgentSpace:
    """What one agent of the environment observes and does."""

    name: str
    """the environment's name of the agent (PettingZoo ``possible_agents`` entry)."""
    obs_dim: int
    """size of its flat float observation."""
    action: ActionSpace
    """its action space."""

    def __post_init__(self) -> None:
        if isinstance(self.action, dict):
            object.__setattr__(self, "action", ActionSpace(**self.action))
        if self.obs_dim < 1:
            raise ValueError(f"agent {self.name!r}: obs_dim must be >= 1, got {self.obs_dim}")


def spaces_from_dicts(items: Any) -> tuple[AgentSpace, ...]:
    """``RunConfig.env_spaces`` read back from JSON (a list of dicts), or kept as given."""
    return tuple(s if isinstance(s, AgentSpace) else AgentSpace(**s) for s in items)


def box_dim(actions: Sequence[ActionSpace]) -> int | None:
    """d when every agent acts in a box of d entries, None when every agent's actions are
    discrete; ValueError for a team that mixes the two or has boxes of different sizes (the
    joint action is one (B, N) int or (B, N, d) float array)."""
    kinds = {a.kind for a in actions}
    if kinds == {ActionKind.DISCRETE}:
        return None
    sizes = {a.size for a in actions}
    if kinds != {ActionKind.BOX} or len(sizes) != 1:
        raise ValueError(
            "every agent must act in Discrete spaces, or every agent in a Box of one size; got "
            + ", ".join(f"{a.kind}({a.size})" for a in actions)
        )
    return sizes.pop()


def blank_joint_actions(actions: Sequence[ActionSpace], rows: int) -> np.ndarray:
    """The joint action of ``rows`` episodes before any was taken: int64 (rows, N) of -1, or
    float32 (rows, N, d) of 0 for box action spaces."""
    d = box_dim(actions)
    if d is None:
        return np.full((rows, len(actions)), -1, dtype=np.int64)
    return np.zeros((rows, len(actions), d), dtype=np.float32)
