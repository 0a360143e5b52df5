"""Observation sizes of the paper's tasks: what a learner needs to build its networks without
loading the world (env_server builds the observations; tests/env_server checks they match).

Navigation (per agent): velocity 2, position 2, N landmarks 2N, N - 1 other agents 2(N - 1).
Treasure (K banks = colours, T treasures, N = H + K agents): position 2, velocity 2, (hunters
only) the colour held K, each other agent 4 + 2K, each treasure 2 + K.
"""

from __future__ import annotations

from run_contract.tasks import Task


def navigation_obs_dim(n_agents: int) -> int:
    """Size of one agent's observation: velocity, position, N landmarks, N-1 other agents."""
    return 4 * n_agents + 2


def treasure_obs_dims(hunters: int, banks: int, treasures: int) -> list[int]:
    """Observation sizes in agent order (hunters first, then banks)."""
    n_agents = hunters + banks
    common = 4 + (n_agents - 1) * (4 + 2 * banks) + treasures * (2 + banks)
    return [common + banks] * hunters + [common] * banks


def obs_dims(task: str, n_agents: int, hunters: int, banks: int) -> list[int]:
    """Every agent's observation size for a task as RunConfig describes it (as many treasures
    as hunters)."""
    if task == Task.NAVIGATION:
        return [navigation_obs_dim(n_agents)] * n_agents
    if task == Task.TREASURE:
        return treasure_obs_dims(hunters, banks, hunters)
    raise ValueError(f"unknown task {task!r}")
