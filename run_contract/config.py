"""The resolved configuration of one run, shared by every process of it.

The launcher writes it as `<run-dir>/config.json`; every process loads that file (`--config`),
so all of them derive the same schedule, seeds and sizes. It holds no private data.
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig
from run_contract.roles import Mode
from run_contract.rundir import PUBLIC_FILE, atomic_write

TASKS = ("navigation", "treasure")
"""the paper's two tasks (env_server builds them)."""
BACKENDS = ("vector", "mpe2")
"""env steppers: numpy-vectorised copies, or mpe2's own environments one by one."""
NAMED_TOPOLOGIES = ("ring", "line", "star", "complete")
"""communication graphs built from N alone (topology.build)."""
TOPOLOGIES = (*NAMED_TOPOLOGIES, "edges")
"""every graph kind: the named ones, or an explicit edge list (RunConfig.edges)."""
SCHEDULES = ("cyclic", "random", "matching")
"""ADMM activation schedules (topology.schedule)."""
REWARD_MODES = ("paper", "shared")
"""the paper's private rewards, or mpe2's own shared reward."""
PAPER_TABLE: dict[tuple[str, int], tuple[float, int, float]] = {
    # (task, N): (δ/N, ADMM activations K, β) -- the paper's Table I
    ("navigation", 3): (0.003, 100, 1.0),
    ("navigation", 6): (0.003, 150, 1.0),
    ("treasure", 8): (0.001, 200, 5.0),
    ("treasure", 12): (0.001, 500, 5.0),
}
MODES = tuple(Mode)
RUN_ID = re.compile(r"[A-Za-z0-9_.-]+")


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run; every field is a plain JSON value or a nested config."""

    run_id: str = "demo"
    """names the run's key space: matrpo/<run_id>/**."""
    task: str = "navigation"
    """'navigation' (Cooperative Navigation) or 'treasure' (Cooperative Treasure Collection)."""
    n_agents: int = 3
    """navigation: number of agents (and landmarks)."""
    hunters: int = 6
    """treasure: number of hunters."""
    banks: int = 2
    """treasure: number of banks."""
    reward_mode: str = "paper"
    """'paper' (private rewards of the paper's modified tasks) or 'shared' (mpe2's own)."""
    max_cycles: int = 100
    """episode length of the environment."""
    env_backend: str = "vector"
    """'vector' (numpy, batched) or 'mpe2' (mpe2's own per-env loop)."""
    mode: Mode = Mode.MATRPO
    """the learner roles: matrpo, independent (independent TRPO) or centralized (one TRPO
    learner); given as a string, it becomes a :class:`~run_contract.roles.Mode`."""
    iterations: int = 10
    """policy iterations."""
    episodes: int = 20
    """B: episodes stepped in lockstep per iteration."""
    steps: int = 100
    """T: steps per episode per iteration (M = B·T samples)."""
    rollout_chunks: int = 1
    """C: the B episodes are split into C equal chunks that the env server and the agents
    pipeline over the bus (the env steps one chunk while the agents act on the next); the
    samples are the same as with 1 (each episode keeps its seed and place in the batch)."""
    seed: int = 0
    """run seed: environment resets, network initialisation, action sampling, schedules."""
    topology: str = "ring"
    """communication graph: ring, line, star, complete or edges."""
    edges: tuple[tuple[int, int], ...] = ()
    """the edge list when topology == 'edges'."""
    schedule: str = "cyclic"
    """ADMM activation schedule: cyclic, random or matching."""
    update: UpdateConfig = field(default_factory=UpdateConfig)
    """the policy update."""
    critic: CriticConfig = field(default_factory=CriticConfig)
    """the critic and advantages."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """network sizes."""
    torch_threads: int = 1
    """torch intra-op threads per process (N processes share the machine's cores)."""
    step_timeout_s: float = 60.0
    """how long the env server waits for all actions of one step (see step_budget_s; agents
    wait for an observation a little longer than the env server waits for the step before)."""
    link_timeout_s: float = 120.0
    """how long an agent waits for a neighbour's link message."""
    start_timeout_s: float = 120.0
    """how long processes wait for every peer's liveliness token at start."""

    def __post_init__(self) -> None:
        problems = []
        if not RUN_ID.fullmatch(self.run_id):
            problems.append(f"run_id {self.run_id!r} may only use letters, digits, '_', '.', '-'")
        if self.task not in TASKS:
            problems.append(f"task must be one of {TASKS}, got {self.task!r}")
        if self.mode in MODES:
            object.__setattr__(self, "mode", Mode(self.mode))  # "matrpo" -> Mode.MATRPO
        else:
            problems.append(f"mode must be one of {[str(m) for m in MODES]}, got {self.mode!r}")
        for name, allowed in (
            ("env_backend", BACKENDS),
            ("topology", TOPOLOGIES),
            ("schedule", SCHEDULES),
            ("reward_mode", REWARD_MODES),
        ):
            if getattr(self, name) not in allowed:
                problems.append(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in (
            "iterations",
            "episodes",
            "steps",
            "rollout_chunks",
            "max_cycles",
            "torch_threads",
        ):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1")
        if self.rollout_chunks >= 1 and self.episodes % self.rollout_chunks:
            problems.append(
                f"episodes ({self.episodes}) must be a multiple of rollout_chunks "
                f"({self.rollout_chunks})"
            )
        if self.task == "navigation" and self.n_agents < 2:
            problems.append("navigation needs n_agents >= 2")
        if self.task == "treasure" and (self.hunters < 1 or self.banks < 1):
            problems.append("treasure needs hunters >= 1 and banks >= 1")
        if self.seed < 0:
            problems.append("seed must be >= 0")
        if problems:
            raise ValueError("invalid run config: " + "; ".join(problems))

    @property
    def agents(self) -> int:
        """N, the number of agents in the task."""
        return self.n_agents if self.task == "navigation" else self.hunters + self.banks

    @property
    def samples(self) -> int:
        """M = B·T samples per iteration."""
        return self.episodes * self.steps

    @property
    def chunk_episodes(self) -> int:
        """B / C: episodes per rollout chunk."""
        return self.episodes // self.rollout_chunks

    def step_budget_s(self, step: int) -> float:
        """How long the env server waits for the actions of `step`: at step 0 the agents may
        still be updating (ADMM), so it gets the update's budget too (docs/protocol.md)."""
        if step > 0:
            return self.step_timeout_s
        return self.step_timeout_s + max(1, self.update.admm_activations) * self.link_timeout_s

    def reset_seed(self, iteration: int) -> int:
        """Seed of the env server's reset at the start of `iteration` (docs/protocol.md)."""
        return self.seed * 1_000_003 + iteration

    def learner_name(self, q: int) -> str:
        """Process name (and run-dir folder) of learner q: 'central' for the centralized
        learner, else 'agent_<q>'."""
        return self.mode.learner_name(q)

    def learner_names(self) -> list[str]:
        """Every learner's process name, in id order."""
        return self.mode.learner_names(self.agents)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for env_server.make_env / BatchedEnv beyond the task name."""
        common = {"reward_mode": self.reward_mode, "max_cycles": self.max_cycles}
        if self.task == "navigation":
            return {"n_agents": self.n_agents, **common}
        return {"hunters": self.hunters, "banks": self.banks, **common}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        data = dict(data)
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown run config fields: {sorted(unknown)}")
        nested = {"update": UpdateConfig, "critic": CriticConfig, "network": NetworkConfig}
        for name, kind in nested.items():
            if name in data and isinstance(data[name], dict):
                sub = dict(data[name])
                if kind is NetworkConfig and "hidden" in sub:
                    sub["hidden"] = tuple(sub["hidden"])
                data[name] = kind(**sub)
        if "edges" in data:
            data["edges"] = tuple(tuple(e) for e in data["edges"])
        return cls(**data)

    def save(self, path: Path) -> None:
        """Write atomically as JSON, readable by every process (it holds no private data)."""
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True).encode()
        atomic_write(path, text, mode=PUBLIC_FILE)

    @classmethod
    def load(cls, path: Path) -> RunConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))


def paper_update(cfg: RunConfig) -> RunConfig:
    """`cfg` with δ/N, K and β from the paper's Table I where it lists the task and size."""
    entry = PAPER_TABLE.get((cfg.task, cfg.agents))
    if entry is None:
        return cfg
    max_kl, activations, beta = entry
    update = dataclasses.replace(cfg.update, max_kl=max_kl, admm_activations=activations, beta=beta)
    return dataclasses.replace(cfg, update=update)


def paper_table_help(column: int, fallback: float) -> str:
    """``(default: ...)`` help text of a flag whose default is column ``column`` of Table I
    (0: δ/N, 1: K, 2: β) where it lists the task and N, else ``fallback``."""
    rows = ", ".join(f"{task} N={n}: {v[column]:g}" for (task, n), v in PAPER_TABLE.items())
    return f"(default: Table I for the task and N -- {rows}; otherwise {fallback:g})"
