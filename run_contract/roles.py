"""The learner roles of a run: one type instead of mode strings compared everywhere.

``RunConfig.mode`` is a :class:`Mode`. A mode says how many learner processes a run has and
what each of them is: its process (and run-dir folder, and bus user) name, whose observations
it sees, whose actions it sends, how many policy heads it has and which columns of the joint
action they model, and whether it takes part in ADMM consensus. ``Mode`` is a ``str`` enum, so
``config.json`` and every message keep the plain strings ``"matrpo"``, ``"independent"`` and
``"centralized"``.
"""

from __future__ import annotations

from enum import StrEnum

CENTRAL = "central"
"""process, folder, bus user and liveliness role of the one centralized learner."""
AGENT = "agent"
"""liveliness role of a per-agent learner (its process name is ``agent_<q>``)."""


def agent_name(q: int) -> str:
    """Process, folder and bus user name of agent q's learner."""
    return f"{AGENT}_{q}"


class Mode(StrEnum):
    """How the learners of a run are organised."""

    MATRPO = "matrpo"
    """N learners, one per agent, each modelling the joint policy; ADMM consensus (the paper)."""
    INDEPENDENT = "independent"
    """N learners, one per agent, each modelling only its own action (independent TRPO)."""
    CENTRALIZED = "centralized"
    """one learner that sees every observation and acts for every agent (centralized TRPO)."""

    @property
    def runs_admm(self) -> bool:
        """Whether the learners reach consensus over the links (and pool advantage scales)."""
        return self is Mode.MATRPO

    @property
    def is_central(self) -> bool:
        """Whether one learner acts for the whole team."""
        return self is Mode.CENTRALIZED

    @property
    def token_role(self) -> str:
        """The role part of the learners' liveliness keys: ``central`` or ``agent``."""
        return CENTRAL if self.is_central else AGENT

    def n_learners(self, n_agents: int) -> int:
        """How many learner processes a run of N agents has."""
        return 1 if self.is_central else n_agents

    def learner_ids(self, n_agents: int) -> list[int]:
        """The ids q of the learners (``[0]`` for the centralized learner)."""
        return list(range(self.n_learners(n_agents)))

    def learner_name(self, q: int) -> str:
        """Process, run-dir folder and bus user name of learner q."""
        return CENTRAL if self.is_central else agent_name(q)

    def learner_names(self, n_agents: int) -> list[str]:
        """The names of every learner of a run of N agents, in id order."""
        return [self.learner_name(q) for q in self.learner_ids(n_agents)]

    def views(self, q: int, n_agents: int) -> list[int]:
        """The agents whose observations learner q reads (and whose actions it sends)."""
        return list(range(n_agents)) if self.is_central else [q]

    def n_heads(self, n_agents: int) -> int:
        """Policy heads of a learner: one per agent of the joint policy, or its own only."""
        return 1 if self is Mode.INDEPENDENT else n_agents

    def action_columns(self, q: int, n_agents: int) -> list[int]:
        """The columns of the joint action that learner q's heads model, head by head."""
        return [q] if self is Mode.INDEPENDENT else list(range(n_agents))

    def act_heads(self, q: int, n_agents: int) -> list[int]:
        """The heads learner q acts with, in the order of :meth:`views`."""
        if self.is_central:
            return list(range(n_agents))
        return [0] if self is Mode.INDEPENDENT else [q]
