"""The resolved configuration of one run, shared by every process of it.

The launcher writes it as `<run-dir>/config.json`; every process loads that file (`--config`),
so all of them derive the same schedule, seeds and sizes. It holds no private data.
`with_overrides` applies command-line ``SECTION.FIELD=VALUE`` assignments to a RunConfig.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import json
import logging
import re
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig
from run_contract.options import EnvBackend, RewardMode, ScheduleKind, choices, option
from run_contract.roles import Mode
from run_contract.rundir import PUBLIC_FILE, atomic_write
from run_contract.sizes import obs_dims
from run_contract.spaces import ActionSpace, AgentSpace, spaces_from_dicts
from run_contract.tasks import TASKS, Task

log = logging.getLogger("run_contract.config")

BACKENDS = choices(EnvBackend)
"""env steppers: numpy-vectorised copies, or mpe2's own environments one by one."""
NAMED_TOPOLOGIES = ("ring", "line", "star", "complete")
"""communication graphs built from N alone (topology.build)."""
TOPOLOGIES = (*NAMED_TOPOLOGIES, "edges")
"""every graph kind: the named ones, or an explicit edge list (RunConfig.edges)."""
SCHEDULES = choices(ScheduleKind)
"""ADMM activation schedules (topology.schedule)."""
REWARD_MODES = choices(RewardMode)
"""the paper's private rewards, or mpe2's own shared reward."""
PAPER_TABLE: dict[tuple[str, int], tuple[float, int, float]] = {
    # (task, N): (δ/N, ADMM activations K, β) -- the paper's Table I
    (Task.NAVIGATION, 3): (0.003, 100, 1.0),
    (Task.NAVIGATION, 6): (0.003, 150, 1.0),
    (Task.TREASURE, 8): (0.001, 200, 5.0),
    (Task.TREASURE, 12): (0.001, 500, 5.0),
}
MODES = tuple(Mode)
RUN_ID = re.compile(r"[A-Za-z0-9_.-]+")
ENV_FACTORY = re.compile(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*")
"""``package.module:callable`` (the callable may be an attribute path, ``mod:Class.make``)."""
TASK_ACTIONS = 5
"""{stay, left, right, down, up}: every agent's discrete actions in both particle tasks."""


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run; every field is a plain JSON value or a nested config."""

    run_id: str = "demo"
    """names the run's key space: matrpo/<run_id>/**."""
    task: Task = Task.NAVIGATION
    """'navigation' (Cooperative Navigation) or 'treasure' (Cooperative Treasure Collection);
    unused when ``env`` is set."""
    env: str = ""
    """a PettingZoo ParallelEnv factory 'package.module:callable' to train instead of
    ``task`` (docs/environments.md says what it must return); empty: the paper's task."""
    env_options: dict[str, Any] = field(default_factory=dict)
    """keyword arguments of the ``env`` factory (JSON values; ``--env-kwargs``)."""
    env_spaces: tuple[AgentSpace, ...] = ()
    """``env``'s agents in order, with observation sizes and action spaces, read off one copy
    by the launcher (env_server.inspect_env) so that no other process has to build one."""
    n_agents: int = 3
    """navigation: number of agents (and landmarks)."""
    hunters: int = 6
    """treasure: number of hunters."""
    banks: int = 2
    """treasure: number of banks."""
    reward_mode: RewardMode = RewardMode.PAPER
    """'paper' (private rewards of the paper's modified tasks) or 'shared' (mpe2's own)."""
    max_cycles: int = 100
    """episode length of the environment."""
    env_backend: EnvBackend = EnvBackend.VECTOR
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
    schedule: ScheduleKind = ScheduleKind.JACOBI
    """ADMM activation schedule: cyclic, random, matching or jacobi (every link each round)."""
    update: UpdateConfig = field(default_factory=UpdateConfig)
    """the policy update."""
    critic: CriticConfig = field(default_factory=CriticConfig)
    """the critic and advantages."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """network sizes."""
    torch_threads: int = 1
    """torch intra-op threads per process (N processes share the machine's cores)."""
    tensorboard: bool = False
    """every process also writes its metrics as TensorBoard scalars under <run-dir>/<process>/tb/
    (run_contract/tensorboard.py; needs the tensorboard extra)."""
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
        if self.task in TASKS:
            object.__setattr__(self, "task", Task(self.task))  # "treasure" -> Task.TREASURE
        else:
            problems.append(f"task must be one of {[str(t) for t in TASKS]}, got {self.task!r}")
        object.__setattr__(self, "env_spaces", spaces_from_dicts(self.env_spaces))
        if self.env and not ENV_FACTORY.fullmatch(self.env):
            problems.append(f"env must be 'package.module:callable', got {self.env!r}")
        if not isinstance(self.env_options, dict) or not all(
            isinstance(k, str) for k in self.env_options
        ):
            problems.append(f"env_options must be a dict with string keys: {self.env_options!r}")
        if not self.env and (self.env_options or self.env_spaces):
            problems.append("env_options and env_spaces belong to an env factory: set env too")
        if self.mode in MODES:
            object.__setattr__(self, "mode", Mode(self.mode))  # "matrpo" -> Mode.MATRPO
        else:
            problems.append(f"mode must be one of {[str(m) for m in MODES]}, got {self.mode!r}")
        for name, kind in (
            ("env_backend", EnvBackend),
            ("schedule", ScheduleKind),
            ("reward_mode", RewardMode),
        ):
            try:  # "cyclic" -> ScheduleKind.CYCLIC
                object.__setattr__(self, name, option(kind, getattr(self, name), name))
            except ValueError as err:
                problems.append(str(err))
        if self.topology not in TOPOLOGIES:
            problems.append(f"topology must be one of {TOPOLOGIES}, got {self.topology!r}")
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
        if not self.env and self.task is Task.NAVIGATION and self.n_agents < 2:
            problems.append("navigation needs n_agents >= 2")
        if not self.env and self.task is Task.TREASURE and (self.hunters < 1 or self.banks < 1):
            problems.append("treasure needs hunters >= 1 and banks >= 1")
        if self.seed < 0:
            problems.append("seed must be >= 0")
        if problems:
            raise ValueError("invalid run config: " + "; ".join(problems))

    @property
    def agents(self) -> int:
        """N, the number of agents in the task (in ``env_spaces`` for an env factory)."""
        if self.env:
            return len(self.env_spaces)
        return self.n_agents if self.task is Task.NAVIGATION else self.hunters + self.banks

    @property
    def env_name(self) -> str:
        """What is trained, for titles and tables: the task, or the env factory."""
        return self.env or self.task

    def agent_spaces(self) -> tuple[AgentSpace, ...]:
        """Every agent's observation size and action space, in agent order, without building
        a world: from the task's parameters, or ``env_spaces`` for an env factory."""
        if self.env:
            if not self.env_spaces:
                raise ValueError(
                    f"env {self.env!r}: env_spaces is empty; the launcher fills it from one copy "
                    "of the env (env_server.inspect_env)"
                )
            return self.env_spaces
        dims = obs_dims(self.task, self.n_agents, self.hunters, self.banks)
        action = ActionSpace.discrete(TASK_ACTIONS)
        return tuple(AgentSpace(f"agent_{q}", d, action) for q, d in enumerate(dims))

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
        """Keyword arguments for env_server.make_env / BatchedEnv beyond the task name (the
        env factory's own, ``env_options``, when ``env`` is set)."""
        if self.env:
            return dict(self.env_options)
        common = {"reward_mode": self.reward_mode, "max_cycles": self.max_cycles}
        if self.task is Task.NAVIGATION:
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
                if kind is UpdateConfig and "cg_iters" in sub:
                    # before primal_cg_iters existed, cg_iters was the primal step's budget too:
                    # a config written then keeps computing what it computed
                    sub.setdefault("primal_cg_iters", sub["cg_iters"])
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
        """The config saved at ``path`` (see :meth:`from_saved`)."""
        return cls.from_saved(json.loads(Path(path).read_text()), str(path))

    @classmethod
    def from_saved(cls, data: dict[str, Any], where: str) -> RunConfig:
        """A config that :meth:`to_dict` wrote (a config.json, a sweep manifest's entry). A
        saved config has every field; one written before a field existed gets its default
        (or, for ``update.primal_cg_iters``, the ``cg_iters`` it then meant), which may compute
        differently from the run that wrote it: such fields are named in a warning, with
        ``where`` the config came from."""
        cfg = cls.from_dict(data)
        full = cfg.to_dict()
        missing = tuple(m for m in missing_fields(data, full) if m not in NEUTRAL_FIELDS)
        if missing and missing not in _WARNED:
            _WARNED.add(missing)  # once per process: a sweep's runs all lack the same ones
            log.warning(
                "%s has no %s (written before they existed): loaded as %s "
                "(not repeated for other configs missing the same fields)",
                where,
                ", ".join(missing),
                ", ".join(f"{m}={_lookup(full, m)!r}" for m in missing),
            )
        return cfg


NEUTRAL_FIELDS = frozenset(
    {"env", "env_options", "env_spaces", "tensorboard", "network.log_std_init"}
)
"""fields whose default is what every config written before them did (train the task, write
no TensorBoard files): their absence changes nothing, so it is not warned about."""
_WARNED: set[tuple[str, ...]] = set()
"""the sets of missing fields `RunConfig.from_saved` has warned about in this process."""


def missing_fields(saved: dict[str, Any], full: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the fields of ``full`` (a complete ``to_dict``) absent from ``saved``."""
    out = []
    for name, value in full.items():
        if name not in saved:
            out.append(prefix + name)
        elif isinstance(value, dict) and isinstance(saved[name], dict):
            out += missing_fields(saved[name], value, f"{prefix}{name}.")
    return out


def _lookup(tree: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        tree = tree[part]
    return tree


def paper_update(cfg: RunConfig) -> RunConfig:
    """`cfg` with δ/N, K and β from the paper's Table I where it lists the task and size."""
    entry = None if cfg.env else PAPER_TABLE.get((cfg.task, cfg.agents))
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


# --------------------------------------------------------------------------- overrides


class OverrideError(ValueError):
    """A ``SECTION.FIELD=VALUE`` assignment that names no field, or whose value does not parse
    as the field's type or is refused by the config's own checks."""


DERIVED_FIELDS = frozenset({"env_spaces"})
"""RunConfig fields the launcher derives (from the env factory), never given by hand."""
_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")


def with_overrides(cfg: RunConfig, assignments: Sequence[str]) -> RunConfig:
    """``cfg`` with each assignment applied in turn: ``SECTION.FIELD=VALUE`` for a field of a
    nested config (``update.beta=3``, ``critic.epochs=10``, ``network.hidden=64,64``) or
    ``FIELD=VALUE`` for one of RunConfig's own (``schedule=random``).

    VALUE is parsed by the field's declared type: bool (true/false, yes/no, on/off, 1/0), int,
    float, str, an enum by value (``mode=independent``), ``X | None`` (``none``), and tuples as
    comma-separated items (``64,64``; ``()`` or nothing for the empty tuple) or as a JSON list
    (``edges=[[0,1],[1,2]]``). The result passes RunConfig's own validation. Raises
    :class:`OverrideError` naming the assignment: no ``=``, an unknown field (with the close
    names), a section without a field, a value of the wrong type, the same field twice, or a
    value the config refuses."""
    seen: dict[str, str] = {}
    pending: list[tuple[str, str, str]] = []
    for text in assignments:
        name, sep, raw = text.partition("=")
        name = name.strip()
        if not sep or not name:
            raise OverrideError(f"{text!r}: expected SECTION.FIELD=VALUE (or FIELD=VALUE)")
        if name in seen:
            raise OverrideError(f"{text!r}: {name} is already set by {seen[name]!r}")
        seen[name] = text
        pending.append((name, raw, text))
    # a value may be refused only until another assignment lands (update.other_heads=copies
    # needs update.guard=false): apply what passes, pass after pass, until nothing is left
    # or a pass changes nothing; then the first refusal is the error
    while pending:
        refused: list[tuple[str, str, str]] = []
        first: OverrideError | None = None
        for name, raw, text in pending:
            try:
                cfg = _assign(cfg, name.split("."), raw, text)
            except OverrideError as err:
                refused.append((name, raw, text))
                first = first or err
        if len(refused) == len(pending):
            raise first
        pending = refused
    return cfg


def settable_fields(kind: type = RunConfig, prefix: str = "") -> dict[str, Any]:
    """Every name :func:`with_overrides` accepts, with its type: ``{"update.beta": float, ...}``."""
    out: dict[str, Any] = {}
    for name, hint in typing.get_type_hints(kind).items():
        if name not in {f.name for f in dataclasses.fields(kind)} or name in DERIVED_FIELDS:
            continue
        if dataclasses.is_dataclass(hint):
            out.update(settable_fields(hint, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = hint
    return out


def _assign(obj: Any, parts: list[str], raw: str, text: str, prefix: str = "") -> Any:
    """``obj`` (a config dataclass) with the field at ``parts`` set from ``raw``."""
    kind = type(obj)
    hints = typing.get_type_hints(kind)
    names = [f.name for f in dataclasses.fields(kind)]
    name, path = parts[0], f"{prefix}{parts[0]}"
    if name not in names:
        known = list(settable_fields(RunConfig))
        close = difflib.get_close_matches(f"{prefix}{'.'.join(parts)}", known, n=3)
        guess = f" (did you mean {', '.join(close)}?)" if close else ""
        where = f"fields of {prefix[:-1]}" if prefix else "RunConfig's fields"
        raise OverrideError(f"{text!r}: unknown field {path!r}{guess}; {where}: {', '.join(names)}")
    hint = hints[name]
    if dataclasses.is_dataclass(hint):
        if len(parts) == 1:
            fields = ", ".join(f"{path}.{f.name}" for f in dataclasses.fields(hint))
            raise OverrideError(f"{text!r}: {path} is a section; set one of its fields: {fields}")
        value = _assign(getattr(obj, name), parts[1:], raw, text, f"{path}.")
    elif len(parts) > 1:
        raise OverrideError(f"{text!r}: {path} is a field ({_type_name(hint)}), not a section")
    else:
        try:
            value = parse_value(raw, hint)
        except ValueError as err:
            raise OverrideError(f"{text!r}: {path} expects {_type_name(hint)}: {err}") from err
    try:
        return dataclasses.replace(obj, **{name: value})
    except (TypeError, ValueError) as err:
        if isinstance(err, OverrideError):
            raise
        raise OverrideError(f"{text!r}: {err}") from err


def parse_value(raw: str, hint: Any) -> Any:
    """``raw`` (command-line text) as a value of type ``hint``; ValueError if it is not one."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    text = raw.strip()
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in ("none", "null"):
            return None
        errors = []
        for alternative in (a for a in args if a is not type(None)):
            try:
                return parse_value(raw, alternative)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError("; ".join(errors))
    if hint is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ValueError(f"{raw!r} is not one of {'/'.join(_TRUE + _FALSE)}")
    if hint is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"{raw!r} is not an integer") from None
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"{raw!r} is not a number") from None
    if hint is str:
        return raw
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(text)
        except ValueError:
            choices = ", ".join(str(m.value) for m in hint)
            raise ValueError(f"{raw!r} is not one of {choices}") from None
    if origin is tuple:
        return _parse_tuple(text, args)
    if origin is dict:
        return parse_json(text, dict)
    raise ValueError(f"{_type_name(hint)} cannot be given on the command line")


def parse_json(text: str, kind: type[list] | type[dict]) -> Any:
    """``text`` as a JSON list or object (``kind``); ValueError naming what it is not."""
    what = "a JSON list" if kind is list else "a JSON object"
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{text!r} is not {what} ({err.msg})") from None
    if not isinstance(value, kind):
        raise ValueError(f"{text!r} is not {what}")
    return value


def _parse_tuple(text: str, args: tuple[Any, ...]) -> tuple[Any, ...]:
    if text.startswith("["):
        items = parse_json(text, list)
        items = [x if isinstance(x, str) else json.dumps(x) for x in items]
    else:
        inner = text[1:-1] if text.startswith("(") and text.endswith(")") else text
        items = [x.strip() for x in inner.split(",")] if inner.strip() else []
        if any(not x for x in items) and items[-1:] != [""]:
            raise ValueError(f"{text!r} has an empty item")
        items = [x for x in items if x]  # "64," is a one-tuple
    if len(args) == 2 and args[1] is Ellipsis:
        kinds = [args[0]] * len(items)
    else:
        kinds = list(args)
        if len(items) != len(kinds):
            raise ValueError(f"{text!r} has {len(items)} items, expected {len(kinds)}")
    return tuple(parse_value(x, k) for x, k in zip(items, kinds, strict=True))


def _type_name(hint: Any) -> str:
    """How an error message names the type ``hint``: 'float', 'tuple of int', ..."""
    if hint is bool:
        return "bool (true/false)"
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return f"one of {', '.join(str(m.value) for m in hint)}"
    if isinstance(hint, type) and typing.get_origin(hint) is None:
        return hint.__name__
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            inner = _type_name(args[0])
            example = "[[0,1],[1,2]]" if typing.get_origin(args[0]) is tuple else "1,2 or [1,2]"
            return f"tuple of {inner} (e.g. {example})"
        return f"({', '.join(_type_name(a) for a in args)})"
    return str(hint)
