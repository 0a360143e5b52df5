"""Environment server: the paper's two tasks as PettingZoo envs and a batched stepper.

Public interface:

* :func:`make_env` -- ``make_env("navigation", n_agents=3, reward_mode="paper",
  max_cycles=100)`` or ``make_env("treasure", hunters=6, banks=2, reward_mode="paper",
  max_cycles=100)``: a PettingZoo ``ParallelEnv``.
* :class:`BatchedEnv` -- B copies stepped in lockstep (``backend="vector"`` or ``"mpe2"``),
  returning :class:`StepResult`; :func:`open_env` -- the run's, for its task or its env
  factory (``RunConfig.env``, stepped copy by copy by the generic stepper).
* :func:`inspect_env` -- the agents and spaces of an env factory ``package.module:callable``
  (:class:`EnvSpecError` for one the algorithm cannot train).
* :func:`save_png`, :func:`save_gif` -- write frames from :meth:`BatchedEnv.render_rgb`.
* PettingZoo >= 1.28: both tasks are in its registry on import (:data:`TASK_IDS`),
  ``pettingzoo.make("parallel", "matrpo/Navigation-v0", n_agents=3)``.

See ``docs/environments.md`` for observation layouts, sizes and reward definitions.
"""

from env_server.batched import (
    BACKENDS,
    BatchedEnv,
    StepResult,
    copy_seed,
    open_env,
    with_env_spaces,
)
from env_server.factory import TASKS, make_aec_env, make_env, make_raw_env
from env_server.parallel_backend import EnvSpecError, build_env, inspect_env
from env_server.registry import TASK_IDS, register_tasks
from env_server.render import save_gif, save_png
from run_contract.sizes import navigation_obs_dim, treasure_obs_dims

register_tasks()

__all__ = [
    "BACKENDS",
    "TASKS",
    "TASK_IDS",
    "BatchedEnv",
    "EnvSpecError",
    "StepResult",
    "build_env",
    "copy_seed",
    "inspect_env",
    "make_aec_env",
    "make_env",
    "make_raw_env",
    "navigation_obs_dim",
    "open_env",
    "register_tasks",
    "save_gif",
    "save_png",
    "treasure_obs_dims",
    "with_env_spaces",
]
