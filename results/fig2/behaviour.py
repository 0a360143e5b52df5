"""What the trained teams of Fig. 2 do: their team return split into its terms, per run.

    .venv/bin/python results/fig2/behaviour.py     # writes behaviour.md here

Plays every finished run's final policies (`<setting>/<sweep>/policies/<run>.pt`, kept by the
sweep when the run finished, `matrpo.policies`) and the uniform-random policy on the same
`EPISODES` fresh episodes of the setting's task (the resets of `EVAL_SEED`, none seen in
training), each agent acting on its own observation and sampling its action, as in training.

Navigation (the paper's reward, `env_server.navigation`): the team return of an episode is
the coverage term (agent 0's reward −Σ_l min_j |p_j − p_l| summed over the steps) plus the
collision term (−1 per agent per other agent it touches, every agent, every step). Reported
with them: how many agents are more than `AWAY` from the centre at the episode's end. The
landmarks and the agents' starts are uniform in [−1, 1]², so such an agent has left the part
of the world where the landmarks are (random agents drift to 1.8 from the centre on average).

Treasure collection (the paper's reward, `env_server.treasure`): the team return is the banks'
term (each bank: +5 per treasure picked up or delivered, −0.1 Σ_h d_h, with d_h hunter h's
distance to its target) plus the hunters' collision term (−5 per other hunter a hunter
touches). Reported with them: the treasures picked up and delivered per episode, counted from
the hunters' holdings (a pickup and a delivery by one hunter within one step is neither).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from env_server import BatchedEnv
from matrpo.experiments import confidence_band
from matrpo.policies import load_final_policies
from matrpo.render import seed_actions, team_actions
from matrpo.sweep import POLICIES
from run_contract.config import RunConfig
from run_contract.options import RewardMode
from run_contract.tasks import Task

HERE = Path(__file__).resolve().parent
SETTINGS = ("nav3", "nav6", "treasure8", "treasure12")
EPISODES = 100
"""episodes played per run, all at once (B copies of the world)."""
EVAL_SEED = 20_261_220
"""seed of the played episodes' resets and of the agents' action sampling."""
AWAY = 5.0
"""distance from the centre beyond which an agent has left: the landmarks and the starts lie
in [-1, 1]², and random agents end 1.8 from the centre on average."""
METHODS = ("centralized", "matrpo", "independent", "random")


Act = Callable[[list[np.ndarray], np.ndarray], np.ndarray]
"""(per-agent observations, (B,) episode-start flags) -> (B, N) joint action."""


def navigation_terms(env: BatchedEnv, act: Act, steps: int) -> dict[str, Any]:
    """Play `steps` steps of every copy of `env` with `act(obs, first) -> (B, N) actions`;
    the means over copies of the team return, its coverage and collision terms (they add up
    to it) and the number of agents farther than `AWAY` from the centre at the end; and
    `leavers`, the agents that end farther than that in more than half of the copies."""
    obs = env.reset(seed=EVAL_SEED)
    team = coverage = 0.0
    for t in range(steps):
        res = env.step(act(obs, np.full(env.n_envs, t == 0)))
        world = env.snapshot()
        pos, landmarks = world["agent_pos"], world["landmark_pos"]  # (B, N, 2), (B, L, 2)
        nearest = np.linalg.norm(pos[:, :, None] - landmarks[:, None], axis=-1).min(axis=1)
        coverage -= float(nearest.sum(axis=1).mean())
        team += float(res.rewards.sum(axis=1).mean())
        obs = res.obs
    away = np.linalg.norm(pos, axis=-1) > AWAY  # (B, N)
    return {
        "team": team,
        "coverage": coverage,
        "collisions": team - coverage,
        "away": float(away.sum(axis=1).mean()),
        "leavers": [q for q in range(away.shape[1]) if away[:, q].mean() > 0.5],
    }


def treasure_terms(env: BatchedEnv, act: Act, steps: int) -> dict[str, Any]:
    """As navigation_terms for treasure collection (hunters first, then banks): the means over
    copies of the team return, the banks' and the hunters' terms (they add up to it), and the
    pickups and deliveries per episode."""
    obs = env.reset(seed=EVAL_SEED)
    held = env.snapshot()["holding"]  # (B, H): the colour each hunter holds, -1 for none
    hunters = held.shape[1]
    banks = collisions = pickups = deliveries = 0.0
    for t in range(steps):
        res = env.step(act(obs, np.full(env.n_envs, t == 0)))
        now = env.snapshot()["holding"]
        pickups += float(((held < 0) & (now >= 0)).sum(axis=1).mean())
        deliveries += float(((held >= 0) & (now < 0)).sum(axis=1).mean())
        collisions += float(res.rewards[:, :hunters].sum(axis=1).mean())
        banks += float(res.rewards[:, hunters:].sum(axis=1).mean())
        held, obs = now, res.obs
    return {
        "team": banks + collisions,
        "banks": banks,
        "collisions": collisions,
        "pickups": pickups,
        "deliveries": deliveries,
    }


TERMS: dict[Task, tuple[Callable[[BatchedEnv, Act, int], dict[str, Any]], list[tuple]]] = {
    Task.NAVIGATION: (
        navigation_terms,
        [
            ("team", "team return", 1),
            ("coverage", "coverage term", 1),
            ("collisions", "collision term", 1),
            ("away", "agents away at the end", 2),
        ],
    ),
    Task.TREASURE: (
        treasure_terms,
        [
            ("team", "team return", 1),
            ("banks", "banks' term", 1),
            ("collisions", "hunters' collision term", 1),
            ("pickups", "pickups", 2),
            ("deliveries", "deliveries", 2),
        ],
    ),
}
"""per task: its terms function and the columns of its tables (key, header, digits)."""


def episode_length(cfg: RunConfig) -> int:
    """The steps played: the run's rollout length, at most its task's episode length."""
    return min(cfg.steps, cfg.max_cycles)


def check_measurable(cfg: RunConfig, path: Path) -> None:
    """ValueError unless the terms above are the run's reward: one of the paper's tasks with
    the paper's reward."""
    if cfg.env or cfg.task not in TERMS or cfg.reward_mode is not RewardMode.PAPER:
        raise ValueError(
            f"{path}: only the paper's two tasks with the paper's reward are split into terms"
            f" (this run: {cfg.env or cfg.task}, reward mode {cfg.reward_mode})"
        )


def open_episodes(cfg: RunConfig) -> BatchedEnv:
    """`EPISODES` copies of the run's task, one step longer than the played episodes: a copy
    is reset as soon as its episode ends, and the last step's world must still be this one."""
    kwargs = {**cfg.env_kwargs(), "max_cycles": episode_length(cfg) + 1}
    return BatchedEnv(cfg.task, EPISODES, EVAL_SEED, backend=cfg.env_backend, **kwargs)


def play(cfg: RunConfig, make_act: Callable[[BatchedEnv], Act]) -> dict[str, Any]:
    """The terms of the run's task for the team `make_act(env)` on `open_episodes(cfg)`."""
    env = open_episodes(cfg)
    try:
        return TERMS[cfg.task][0](env, make_act(env), episode_length(cfg))
    finally:
        env.close()


def play_policy_file(path: Path) -> tuple[str, int, dict[str, Any]]:
    """(method, seed, terms of its task) of the finished run kept in policy file `path`."""
    cfg, method, agents = load_final_policies(path)
    check_measurable(cfg, path)
    seed_actions(agents, EVAL_SEED)
    terms = play(cfg, lambda env: lambda obs, first: team_actions(cfg, agents, obs, False, first))
    return method, cfg.seed, terms


def play_random(path: Path) -> dict[str, Any]:
    """The terms of the uniform-random policy on the task of policy file `path`."""
    cfg, _, _ = load_final_policies(path)
    check_measurable(cfg, path)
    rng = np.random.default_rng(EVAL_SEED)

    def uniform(env: BatchedEnv) -> Act:
        counts = np.array(env.n_actions)
        return lambda obs, first: rng.integers(0, counts, size=(env.n_envs, env.n_agents))

    return play(cfg, uniform)


def mean_pm(values: Sequence[float], digits: int = 1) -> str:
    """'mean ± 95% half-width' over seeds ('mean' alone for one value)."""
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    mean, half = confidence_band(np.array(values)[:, None])
    return f"{mean[0]:.{digits}f} ± {half[0]:.{digits}f}"


def run_label(path: Path, method: str) -> str:
    """A run's row label: its method, with its sweep's folder name unless that is one of the
    main sweeps (as in fig2.py), so that e.g. the paper-faithful MATRPO runs get rows of their
    own."""
    sweep = path.parent.parent.name
    return method if sweep in ("matrpo", "baselines") else f"{method} [{sweep}]"


def setting_section(folder: Path) -> list[str]:
    """The markdown of one setting: a row per method (over its runs), then a row per run."""
    files = sorted(folder.glob(f"*/{POLICIES}/*.pt"))
    if not files:
        return ["No finished run has its policies kept here."]
    cfg, _, _ = load_final_policies(files[0])
    check_measurable(cfg, files[0])
    columns = TERMS[cfg.task][1]
    runs = []
    for f in files:
        method, seed, terms = play_policy_file(f)
        runs.append((run_label(f, method), seed, terms))
    runs.append(("random", -1, play_random(files[0])))
    labels = sorted(
        {r[0] for r in runs},
        key=lambda x: (x not in METHODS, METHODS.index(x) if x in METHODS else 0, x),
    )
    lines = [
        "| method | runs | " + " | ".join(header for _, header, _ in columns) + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    for lab in labels:
        mine = [terms for m, _, terms in runs if m == lab]
        cells = [mean_pm([t[key] for t in mine], digits) for key, _, digits in columns]
        lines.append(f"| {lab} | {len(mine)} | " + " | ".join(cells) + " |")
    extra = ["leavers"] if cfg.task is Task.NAVIGATION else []
    headers = [header for _, header, _ in columns] + extra
    lines += ["", "Per run:", "", "| method | seed | " + " | ".join(headers) + " |"]
    lines.append("|---|---|" + "---|" * len(headers))
    for lab, seed, t in sorted(runs, key=lambda r: (labels.index(r[0]), r[1])):
        cells = [f"{t[key]:.{digits}f}" for key, _, digits in columns]
        if extra:
            cells.append(", ".join(map(str, t["leavers"])) or "none")
        shown = "–" if seed < 0 else str(seed)
        lines.append(f"| {lab} | {shown} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    torch.set_num_threads(1)
    text = [
        "# What the trained teams do (generated by `results/fig2/behaviour.py`; do not edit)",
        "",
        f"Each run's final policies on the same {EPISODES} fresh episodes (reset seed "
        f"{EVAL_SEED}), actions sampled; the terms add up to the team return, per episode",
        "(`behaviour.py`'s docstring defines them). Navigation: agents away are those farther",
        f"than {AWAY:g} from the centre at the episode's end (landmarks and starts lie in",
        "[−1, 1]²); leavers: the agents away in more than half of the episodes (agent 0 is the",
        "one rewarded for coverage). Method rows: mean ± 95% Student-t half-width over runs;",
        "the random policy is one run of uniform actions.",
    ]
    for name in SETTINGS:
        folder = HERE / name
        if folder.is_dir():
            text += ["", f"## {name}", "", *setting_section(folder)]
    (HERE / "behaviour.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
