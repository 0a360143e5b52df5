"""One factory for both tasks: :func:`make_env` builds a PettingZoo ``ParallelEnv``."""

from __future__ import annotations

import inspect
from typing import Any

from mpe2._mpe_utils.simple_env import SimpleEnv
from mpe2._mpe_utils.simple_env import make_env as mpe2_wrap
from mpe2.collect_treasure import collect_treasure
from mpe2.simple_spread import simple_spread
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import aec_to_parallel

from env_server.navigation import NavigationEnv
from env_server.treasure import TreasureEnv
from run_contract.tasks import TASKS, Task


def make_raw_env(task: str, **kwargs: Any) -> SimpleEnv:
    """The unwrapped AEC environment (mpe2 ``SimpleEnv`` subclass) of ``task``.

    ``navigation`` accepts ``n_agents=3, reward_mode="paper", max_cycles=100,
    render_mode=None, local_ratio=0.5, dynamic_rescaling=True``;
    ``treasure`` accepts ``hunters=6, banks=2, treasures=None (= hunters),
    reward_mode="paper", max_cycles=100, render_mode=None, dynamic_rescaling=True``.
    """
    envs = {Task.NAVIGATION: NavigationEnv, Task.TREASURE: TreasureEnv}
    if task not in envs:
        raise ValueError(f"task must be one of {[str(t) for t in TASKS]}, got {task!r}")
    env = envs[task]
    unknown = set(kwargs) - set(inspect.signature(env).parameters)
    if unknown:
        raise TypeError(f"unknown {task} arguments: {sorted(unknown)}")
    return env(**kwargs)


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


def make_mpe2_original(task: str, max_cycles: int, **kwargs: Any) -> ParallelEnv:
    """mpe2's own, unmodified ``ParallelEnv`` of the world that ``task`` is built on.

    The reference that our tasks' dynamics are tested against and benchmarked beside:
    ``simple_spread`` for ``navigation`` (``n_agents``), ``collect_treasure`` for ``treasure``
    (``hunters``, ``banks``; as many treasures as hunters). Taken from mpe2's unversioned
    modules (``mpe2.simple_spread.simple_spread``), which every supported mpe2 release has:
    the version-suffixed aliases change between releases (``simple_spread_v3`` in 1.0-1.1,
    ``simple_spread_v4`` in 1.2).
    """
    if task == Task.NAVIGATION:
        return simple_spread.parallel_env(N=kwargs["n_agents"], max_cycles=max_cycles)
    if task == Task.TREASURE:
        hunters = kwargs["hunters"]
        return collect_treasure.parallel_env(
            num_collectors=hunters,
            num_deposits=kwargs["banks"],
            num_treasures=hunters,
            max_cycles=max_cycles,
        )
    raise ValueError(f"task must be one of {[str(t) for t in TASKS]}, got {task!r}")
