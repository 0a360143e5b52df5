"""Env factories for ``matrpo-run --env examples.pettingzoo_envs:<factory>`` (run from the
repository's root; any module on the Python path, or under the current directory, works).

A factory returns a PettingZoo ``ParallelEnv`` whose agents observe flat float vectors and act
in ``Discrete`` spaces (docs/environments.md, "Bring your own environment"). Environments that
observe images or dicts are wrapped here to flat vectors.
"""

from __future__ import annotations

from typing import Any

import supersuit
from pettingzoo import ParallelEnv
from pettingzoo.sisl.pursuit.pursuit import parallel_env as pursuit_parallel_env


def pursuit(**kwargs: Any) -> ParallelEnv:
    """SISL Pursuit with each pursuer's 7×7×3 view flattened to 147 floats.

    ``kwargs`` go to pettingzoo's ``pursuit_v6.parallel_env`` (``n_pursuers``, ``n_evaders``,
    ``max_cycles``, ...)."""
    return supersuit.flatten_v0(pursuit_parallel_env(**kwargs))
