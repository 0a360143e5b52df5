"""The paper's two tasks in PettingZoo's environment registry (PettingZoo >= 1.28).

PettingZoo 1.28 creates environments through a Gymnasium-like registry and warns that the old
module-level creation API will go away. Importing `env_server` registers both tasks there, for
both APIs, so that a PettingZoo user makes them the registry's way::

    import env_server, pettingzoo
    env = pettingzoo.make("parallel", "matrpo/Navigation-v0", n_agents=3)
    env = pettingzoo.make("aec", "matrpo/Treasure-v0", hunters=6, banks=2)

The keyword arguments are those of :func:`env_server.make_raw_env`; ``max_cycles`` defaults to
the paper's T = 100. Older PettingZoo releases (the supported range starts at 1.24.4) have no
registry; there :func:`register_tasks` does nothing and `env_server.make_env` is the way.
"""

from __future__ import annotations

import functools

from env_server.factory import make_aec_env, make_env
from run_contract.tasks import Task

TASK_IDS = {Task.NAVIGATION: "matrpo/Navigation-v0", Task.TREASURE: "matrpo/Treasure-v0"}
"""registry id of each task (namespace ``matrpo``, version 0)."""
DEFAULT_MAX_CYCLES = 100
"""T of Table I, the registry's default episode length."""


def register_tasks() -> list[str]:
    """Register both tasks for ``pettingzoo.make("parallel" | "aec", id)``; the ids registered
    by this call (none when PettingZoo has no registry or they are already there)."""
    try:
        from pettingzoo.env_registry.registration import (
            aec_registry,
            parallel_registry,
            register,
        )
    except ImportError:
        return []
    done = []
    for task, env_id in TASK_IDS.items():
        for kind, registry, factory in (
            ("parallel", parallel_registry, make_env),
            ("aec", aec_registry, make_aec_env),
        ):
            if env_id not in registry:
                register(
                    kind,
                    env_id,
                    entry_point=functools.partial(factory, task),
                    max_cycles=DEFAULT_MAX_CYCLES,
                )
                done.append(f"{kind}:{env_id}")
    return done
