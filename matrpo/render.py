"""Render a trained team acting in its task to an animated GIF (`matrpo-render`).

`matrpo-render runs/demo --out runs/demo/team.gif` loads `<run-dir>/config.json` and every
learner's checkpoint (`agent_<q>/checkpoint.pt`, or `central/checkpoint.pt` for the centralized
baseline), or a sweep's policy file of a finished run (`matrpo-render
results/fig2/nav6/matrpo/policies/matrpo_seed0.pt`, see `matrpo.policies`), plays `--episodes`
fresh episodes of the run's task with the trained policies, and writes the frames of each as
one GIF. Every agent acts on its own observation only, exactly as
in training; `--greedy` takes each head's most likely action instead of sampling.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agent_node.agent import SEED_ACT, Agent, CheckpointError, derive_seed, load_checkpoint
from agent_node.policy import head_logits
from agent_node.steps import learner_input, make_learners
from env_server import BatchedEnv, save_gif
from matrpo.policies import load_final_policies
from run_contract.cli import DefaultsHelpFormatter
from run_contract.config import RunConfig
from run_contract.rundir import LATEST

log = logging.getLogger("matrpo.render")


@dataclass(frozen=True)
class RenderConfig:
    """What to play and how to draw it."""

    episodes: int = 1
    """episodes to play, one after another, in one GIF."""
    steps: int | None = None
    """steps per episode (default: the task's episode length, `max_cycles`)."""
    seed: int = 12345
    """seed of the played episodes' resets and of action sampling (not a training seed)."""
    greedy: bool = False
    """take each head's most likely action instead of sampling from the policy."""
    fps: float = 10.0
    """frames per second of the GIF."""


def checkpoint_path(run_dir: Path, cfg: RunConfig, q: int) -> Path:
    """Where learner `q` of a run keeps its checkpoint (the agent processes' layout)."""
    return run_dir / cfg.learner_name(q) / LATEST


def load_team(run_dir: Path) -> tuple[RunConfig, list[Agent]]:
    """The run's config and its learners with their trained parameters loaded; `run_dir` is a
    run directory, or a sweep's policy file (`<sweep>/policies/<run>.pt`, `matrpo.policies`)."""
    if run_dir.is_file():
        cfg, _, agents = load_final_policies(run_dir)
        return cfg, agents
    config_file = run_dir / "config.json"
    if not config_file.exists():
        raise FileNotFoundError(f"{config_file} not found: is {run_dir} a run directory?")
    cfg = RunConfig.load(config_file)
    agents = make_learners(cfg)
    for agent in agents:
        path = checkpoint_path(run_dir, cfg, agent.q)
        if not path.exists():
            raise FileNotFoundError(f"checkpoint {path} not found")
        state = load_checkpoint(path)  # data only (weights_only=True): no pickled code runs
        try:
            agent.load_state_dict(state)
        except (KeyError, RuntimeError, TypeError, ValueError) as err:
            raise CheckpointError(
                f"checkpoint {path} does not fit the run's learner: {err}"
            ) from err
        log.info("loaded %s (trained for %d iterations)", path, agent.iteration)
    return cfg, agents


def team_actions(
    cfg: RunConfig,
    agents: Sequence[Agent],
    obs: list[np.ndarray],
    greedy: bool,
    first: np.ndarray | None = None,
) -> np.ndarray:
    """The joint action (B, N) of the team on per-agent observations, each agent on its own.

    first: (B,) bool, True where obs starts an episode (for a policy with an observation
    history, `NetworkConfig.policy_history`); None: every row does."""
    first = np.ones(len(obs[0]), dtype=bool) if first is None else first
    if cfg.mode.is_central:
        joint_obs = learner_input(agents[0], obs)
        if not greedy:
            return agents[0].act(joint_obs, first)
        x = agents[0].policy_input(joint_obs, first)
        with torch.no_grad():
            logits = head_logits(agents[0].policy, agents[0].theta, torch.from_numpy(x))
        return logits.argmax(-1).numpy().astype(np.int64)
    if not greedy:
        return np.stack([a.act(obs[a.q], first)[:, 0] for a in agents], axis=1)
    columns = []
    for a in agents:
        x = a.policy_input(obs[a.q], first)
        with torch.no_grad():
            logits = head_logits(a.policy, a.theta, torch.from_numpy(x))
        columns.append(logits[:, a.q, :].argmax(-1).numpy())
    return np.stack(columns, axis=1).astype(np.int64)


def seed_actions(agents: Sequence[Agent], seed: int) -> None:
    """Give each agent's action sampler its own stream of `seed`, as training does (one seed
    for all would make agents with equal action probabilities act alike)."""
    for agent in agents:
        agent.act_gen.manual_seed(derive_seed(seed, agent.q, SEED_ACT))


def play(
    cfg: RunConfig, agents: Sequence[Agent], render: RenderConfig
) -> tuple[list[np.ndarray], list[float]]:
    """Frames of `render.episodes` episodes and each episode's team return."""
    length = min(render.steps or cfg.max_cycles, cfg.max_cycles)
    # one step more than is played: BatchedEnv resets a copy as soon as its episode ends, so
    # at the task's own length the last frame would show the next episode's start
    kwargs = {**cfg.env_kwargs(), "max_cycles": length + 1}
    env = BatchedEnv(cfg.task, 1, render.seed, backend=cfg.env_backend, **kwargs)
    seed_actions(agents, render.seed)
    frames, returns = [], []
    try:
        for episode in range(render.episodes):
            obs = env.reset(seed=render.seed + episode)
            frames.append(env.render_rgb(0))
            total = 0.0
            for t in range(length):
                first = np.full(1, t == 0)  # the policy's history restarts with the episode
                res = env.step(team_actions(cfg, agents, obs, render.greedy, first))
                total += float(res.rewards.sum())
                if res.ended[0]:  # already reset: nothing of this episode left to draw
                    break
                frames.append(env.render_rgb(0))
                obs = res.obs
            returns.append(total)
    finally:
        env.close()
    return frames, returns


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, RenderConfig]:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
    )
    d = RenderConfig()
    p.add_argument(
        "run_dir",
        type=Path,
        help="a run directory (config.json + checkpoints), or a sweep's policies/<run>.pt",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="GIF path (default: <run-dir>/team.gif; for a policy file <run>.gif here)",
    )
    p.add_argument("--episodes", type=int, default=d.episodes, help="episodes to play")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps per episode (default: the task's episode length)",
    )
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the played episodes")
    p.add_argument("--greedy", action="store_true", help="most likely action, not sampled")
    p.add_argument("--fps", type=float, default=d.fps, help="GIF frames per second")
    p.add_argument("--log-level", default="INFO", help="python log level")
    args = p.parse_args(argv)
    if args.episodes < 1 or (args.steps is not None and args.steps < 1) or args.fps <= 0:
        p.error("--episodes and --steps must be >= 1 and --fps > 0")
    return args, RenderConfig(args.episodes, args.steps, args.seed, args.greedy, args.fps)


def main(argv: Sequence[str] | None = None) -> int:
    args, render = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(name)s %(levelname)s %(message)s")
    try:
        cfg, agents = load_team(args.run_dir)
    except (FileNotFoundError, ValueError) as err:
        log.error("%s", err)
        return 2
    if cfg.env:
        log.error("matrpo-render draws the paper's two tasks; %s is an env factory", cfg.env)
        return 2
    log.info("render config: %s", render)
    frames, returns = play(cfg, agents, render)
    # not beside a policy file: its folder is committed with the sweep's results
    default = (
        Path(args.run_dir.with_suffix(".gif").name)
        if args.run_dir.is_file()
        else args.run_dir / "team.gif"
    )
    out = save_gif(frames, args.out or default, fps=render.fps)
    log.info(
        "wrote %s: %d frames, team return per episode %s",
        out,
        len(frames),
        ", ".join(f"{r:.1f}" for r in returns),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
