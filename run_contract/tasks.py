"""The paper's two tasks as one type, not task strings compared in every package.

``RunConfig.task`` is a :class:`Task`. ``Task`` is a ``str`` enum, so ``config.json`` keeps the
plain strings ``"navigation"`` and ``"treasure"``, and a caller may still pass either string.
"""

from __future__ import annotations

from enum import StrEnum


class Task(StrEnum):
    """One of the paper's tasks (section VI-A), built on mpe2 by env_server."""

    NAVIGATION = "navigation"
    """Cooperative Navigation: N agents cover N landmarks without colliding."""
    TREASURE = "treasure"
    """Cooperative Treasure Collection: hunters pick up treasures, banks store them."""


TASKS = tuple(Task)
"""every task, in the order the command lines list them."""
