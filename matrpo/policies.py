"""The trained policies of a sweep's finished runs, kept next to the sweep's results.

    <out>/policies/<method>_seed<s>.pt

A run's folder (`runs/<name>/`: critics, optimiser and RNG states, 1–2 MB per run) is needed
only to continue the run, so a finished run's folder stays on the machine that trained it;
without it the run could be neither played nor analysed anywhere else. So when a run finishes
the sweep writes its acting learners' final policy networks (80–170 KB per learner; the
config's learners, so not the critic-only ones of `agent_critics`) to this file,
which is committed with `returns.csv`: `matrpo-render` plays it and
`results/fig2/behaviour.py` measures it on any machine. The file holds data only (read with
``torch.load(weights_only=True)``)::

    {"format": 1, "method": str, "iteration": int (iterations trained),
     "config": the RunConfig as in config.json, "learners": [acting learner names, in id
     order], "policies": [policy state_dict of each acting learner, in id order]}
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch

from agent_node.agent import Agent, CheckpointError, load_checkpoint
from agent_node.policy import flat_params
from agent_node.steps import make_learners
from matrpo.sweep import RunDir, SweepError
from run_contract.config import RunConfig
from run_contract.rundir import LATEST, PUBLIC_FILE, atomic_write

log = logging.getLogger("matrpo.policies")

FORMAT = 1


def export_final_policies(run: RunDir, path: Path) -> None:
    """Write the policies of the finished run `run` (its acting learners' newest checkpoints,
    which must all be at the run's last iteration) to `path`, atomically. SweepError if they
    are not there or not at the end.

    The acting learners are its config's (`RunConfig.learner_names`): a diagnostic's learners
    that only fit critics (`agent_critics`) are left out, so its file is a centralized run's."""
    acting = [run.path / name for name in run.cfg.learner_names()]
    if not run.learners:
        raise SweepError(f"{run.path.name}: the {run.method} policy has no parameters to keep")
    policies: list[dict[str, torch.Tensor]] = []
    for learner in acting:
        checkpoint = learner / LATEST
        try:
            state = load_checkpoint(checkpoint)
        except (FileNotFoundError, CheckpointError) as err:
            raise SweepError(f"{run.path.name}: no final policy to keep: {err}") from err
        if not isinstance(state.get("policy"), dict) or "iteration" not in state:
            raise SweepError(f"{checkpoint}: not a learner checkpoint (no policy or iteration)")
        if int(state["iteration"]) != run.cfg.iterations:
            raise SweepError(
                f"{checkpoint} holds iteration {state['iteration']}, not the run's last "
                f"({run.cfg.iterations}): the run is not finished"
            )
        policies.append(state["policy"])
    payload = {
        "format": FORMAT,
        "method": run.method,
        "iteration": run.cfg.iterations,
        "config": json.loads(json.dumps(run.cfg.to_dict())),  # plain data, as config.json
        "learners": [learner.name for learner in acting],
        "policies": policies,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: torch.save(payload, f), mode=PUBLIC_FILE)
    log.info("kept the final policies of %s in %s", run.path.name, path)


def load_final_policies(path: Path) -> tuple[RunConfig, str, list[Agent]]:
    """(config, method, learners with the trained policies loaded) from a policy file.

    Only the policies are trained: the learners' critics are fresh, so they can act (play,
    measure), not continue training. ValueError naming the file if it is not a policy file of
    this format or does not fit its own config."""
    try:
        data: Any = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # noqa: BLE001 - any unreadable file is refused the same way
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{path}: not a data-only policy file ({first})") from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path}: not a policy file of format {FORMAT}")
    kinds = {"method": str, "iteration": int, "config": dict, "learners": list, "policies": list}
    wrong = [k for k, kind in kinds.items() if not isinstance(data.get(k), kind)]
    if wrong:
        raise ValueError(f"{path}: a policy file without a valid {', '.join(wrong)}")
    try:
        cfg = RunConfig.from_saved(data["config"], str(path))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: its config is not a run config: {err}") from err
    agents = make_learners(cfg)
    if data["learners"] != cfg.learner_names() or len(data["policies"]) != len(agents):
        raise ValueError(
            f"{path}: holds learners {data['learners']}, its config has {cfg.learner_names()}"
        )
    for agent, state in zip(agents, data["policies"], strict=True):
        try:
            agent.policy.load_state_dict(state)
        except (AttributeError, KeyError, RuntimeError, TypeError) as err:
            raise ValueError(f"{path}: a policy does not fit the config's network: {err}") from err
        agent.theta = flat_params(agent.policy)
        agent.iteration = int(data["iteration"])
    return cfg, str(data["method"]), agents
