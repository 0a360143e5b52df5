"""One factory for both tasks: :func:`make_env` builds a PettingZoo ``ParallelEnv``."""

from __future__ import annotations

from typing import Any

from mpe2._mpe_utils.simple_env import SimpleEnv
from mpe2._mpe_utils.simple_env import make_env as mpe2_wrap
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import aec_to_parallel

from env_server.navigation import NavigationEnv, navigation_kwargs
from env_server.treasure import TreasureEnv, treasure_kwargs

TASKS = ("navigation", "treasure")


def make_raw_env(task: str, **kwargs: Any) -> SimpleEnv:
    """The unwrapped AEC environment (mpe2 ``SimpleEnv`` subclass) of ``task``.

    ``navigation`` accepts ``n_agents=3, reward_mode="paper", max_cycles=100,
    render_mode=None, local_ratio=0.5, dynamic_rescaling=True``;
    ``treasure`` accepts ``hunters=6, banks=2, treasures=None (= hunters),
    reward_mode="paper", max_cycles=100, render_mode=None, dynamic_rescaling=True``.
    """
    if task == "navigation":
        return NavigationEnv(**navigation_kwargs(kwargs))
    if task == "treasure":
        return TreasureEnv(**treasure_kwargs(kwargs))
    raise ValueError(f"task must be one of {TASKS}, got {task!r}")


def make_aec_env(task: str, **kwargs: Any) -> AECEnv:
    """The AEC environment of ``task`` with mpe2's usual wrappers (bounds, order checks)."""
    return mpe2_wrap(lambda **kw: make_raw_env(task, **kw))(**kwargs)


def make_env(task: str, **kwargs: Any) -> ParallelEnv:
    """The PettingZoo ``ParallelEnv`` of one of the paper's tasks.

    Examples::

        make_env("navigation", n_agents=3, reward_mode="paper", max_cycles=100)
        make_env("treasure", hunters=6, banks=2, reward_mode="paper", max_cycles=100)

    See :func:`make_raw_env` for every keyword argument. ``reward_mode="shared"`` gives
    mpe2's own reward. The returned env is mpe2's AEC-to-parallel conversion, so its
    ``unwrapped`` attribute is the :class:`~mpe2._mpe_utils.simple_env.SimpleEnv` whose
    ``world`` holds the state.
    """
    return aec_to_parallel(make_aec_env(task, **kwargs))
