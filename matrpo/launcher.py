"""``matrpo-run``: start one run as separate OS processes on this machine and wait for it.

The launcher resolves the run configuration (``--config`` file, then flags) and writes it to
``<run-dir>/config.json``; starts the embedded Zenoh router (``python -m bus.router``) unless
``--connect`` names an external one; then the env server (``python -m env_server.server``) and
N agents (``python -m agent_node.process --id q``) or, in centralized mode, one learner
(``python -m agent_node.central``). Every process logs to ``<run-dir>/logs/<name>.log``.
It shows a progress bar over iterations (from ``<run-dir>/env_server/returns.jsonl``), stops
everything on Ctrl-C, on a failed process or after ``--timeout-s``, and on success writes
``<run-dir>/learning_curve.png``. All keys of the run live under ``matrpo/<run_id>/``.
``--resume`` restarts a stopped run in the same run dir at the last iteration every process
completed (``run_contract.rundir``); the continuation computes what the uninterrupted run
would have.

With ``--write-config [FILE]`` it only resolves and writes ``<run-dir>/config.json`` (or FILE)
and creates each process's private folder ``<run-dir>/<name>/`` (0700), then exits 0: the first
step of a run whose processes are started one by one elsewhere (docker-compose.yml's ``config``
service, which mounts each folder into its own container, or one process per host), each of
them given ``--config`` that file.

Every process's folder and the logs are private to the user running the run (0700 folders,
0600 files, ``run_contract.rundir.private_dir``); config.json and the plot stay readable.

The embedded router authenticates every process with its own user name and a fresh random
password and enforces an access policy generated from the topology (``bus.access``;
docs/security.md): the credentials live in ``<run-dir>/credentials/`` (mode 0700, secrets
0600) and each child finds its file through ``$MATRPO_CREDENTIALS``, never on a command line.
``--no-auth`` turns this off; with ``--connect``, ``--credentials DIR`` (from ``matrpo-access``)
gives the processes their credentials for an external router that enforces them.

Exit codes: 0 success; 1 a process failed, the router did not come up, or the timeout passed;
2 bad arguments; 130 Ctrl-C (SIGINT); 143 SIGTERM.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import ctypes
import dataclasses
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from bus.access import CREDENTIALS_ENV, credentials_file
from bus.tls import is_tls
from matrpo.access import write_run_access
from matrpo.plots import plot_learning_curve, read_returns
from run_contract import tensorboard
from run_contract.cli import json_object
from run_contract.config import (
    BACKENDS,
    MODES,
    NAMED_TOPOLOGIES,
    SCHEDULES,
    TASKS,
    RunConfig,
    paper_table_help,
    paper_update,
    with_overrides,
)
from run_contract.plumbing import LOG_FORMAT, ExitCode, on_stop_signals, signal_exit_code
from run_contract.rundir import (
    PUBLIC_FILE,
    atomic_write,
    held_run,
    open_private,
    private_dir,
    resume_point,
    truncate_jsonl,
)

log = logging.getLogger("matrpo.launcher")

AGENT_MODULE_ENV = "MATRPO_AGENT_MODULE"
"""Tests only: run this module (or ``.py`` file) instead of ``agent_node.process``."""
CENTRAL_MODULE_ENV = "MATRPO_CENTRAL_MODULE"
"""Tests only: run this module (or ``.py`` file) instead of ``agent_node.central``."""
AGENT_MODULE = "agent_node.process"
CENTRAL_MODULE = "agent_node.central"
ENV_MODULE = "env_server.server"
ROUTER_MODULE = "bus.router"
POLL_S = 0.1
"""how often the supervisor looks at its children and the progress bar is updated."""
ROUTER_READY_S = 15.0
"""how long the embedded router may take to accept on its endpoint before the run fails."""


class LaunchError(RuntimeError):
    """The run failed; the message names the failed process and its log."""


class Interrupted(Exception):
    """SIGINT / SIGTERM reached the launcher."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


# ---------------------------------------------------------------------- arguments


def build_parser() -> argparse.ArgumentParser:
    """The ``matrpo-run`` argument parser (every flag documented in --help)."""
    p = argparse.ArgumentParser(
        prog="matrpo-run",
        description="Run MATRPO (or a baseline) as separate processes over Zenoh: an embedded "
        "router, the env server and one process per agent. Keys live under matrpo/<run_id>/.",
        epilog="Flags left out keep the value of --config, else the default shown. Outputs: "
        "<run-dir>/config.json, env_server/returns.jsonl, agent_<q>/..., logs/<process>.log, "
        "learning_curve.png.",
    )
    d = RunConfig()
    u = d.update
    g = p.add_argument_group("task")
    g.add_argument(
        "--task",
        choices=[str(t) for t in TASKS],
        default=None,
        help=f"which task (default: {d.task})",
    )
    g.add_argument("--agents", type=int, default=None,
                   help=f"navigation: number of agents N (default: {d.n_agents})")  # fmt: skip
    g.add_argument("--hunters", type=int, default=None,
                   help=f"treasure: number of hunters (default: {d.hunters})")  # fmt: skip
    g.add_argument("--banks", type=int, default=None,
                   help=f"treasure: number of banks (default: {d.banks})")  # fmt: skip
    g.add_argument("--env-backend", choices=BACKENDS, default=None,
                   help=f"env stepper (default: {d.env_backend})")  # fmt: skip
    g.add_argument("--env", default=None, metavar="PACKAGE.MODULE:FACTORY",
                   help="train on any PettingZoo ParallelEnv instead of --task, e.g. "
                   "mpe2.simple_spread_v4:parallel_env (docs/environments.md: what a factory "
                   "must return) (default: none: the task)")  # fmt: skip
    g.add_argument("--env-kwargs", type=json_object, default=None, metavar="JSON",
                   help="keyword arguments of the --env factory, a JSON object, e.g. "
                   "'{\"N\": 3, \"max_cycles\": 25}' (default: {})")  # fmt: skip
    g = p.add_argument_group("training")
    g.add_argument("--iterations", type=int, default=None,
                   help=f"policy iterations (default: {d.iterations})")  # fmt: skip
    g.add_argument("--episodes", type=int, default=None,
                   help=f"B: episodes in lockstep per iteration "
                   f"(default: {d.episodes})")  # fmt: skip
    g.add_argument("--steps", type=int, default=None,
                   help=f"T: steps per episode per iteration (default: {d.steps})")  # fmt: skip
    g.add_argument("--seed", type=int, default=None,
                   help=f"run seed: envs, nets, schedules (default: {d.seed})")  # fmt: skip
    g.add_argument("--rollout-chunks", type=int, default=None, help="C: pipeline the B "
                   "episodes in C chunks over the bus (same samples; C must divide B) "
                   f"(default: {d.rollout_chunks})")  # fmt: skip
    g.add_argument("--mode", choices=[str(m) for m in MODES], default=None,
                   help="matrpo, independent TRPO, or centralized TRPO (one learner process) "
                   f"(default: {d.mode})")  # fmt: skip
    g.add_argument("--schedule", choices=SCHEDULES, default=None,
                   help=f"ADMM link schedule (default: {d.schedule})")  # fmt: skip
    g.add_argument("--topology", choices=NAMED_TOPOLOGIES, default=None,
                   help=f"communication graph (default: {d.topology})")  # fmt: skip
    g.add_argument("--admm-activations", type=int, default=None, metavar="K",
                   help="K: ADMM activations per policy iteration "
                   + paper_table_help(1, u.admm_activations))  # fmt: skip
    g.add_argument("--beta", type=float, default=None,
                   help=f"ADMM penalty β {paper_table_help(2, u.beta)}")  # fmt: skip
    g.add_argument("--max-kl", type=float, default=None,
                   help=f"δ/N: each agent's KL bound {paper_table_help(0, u.max_kl)}")  # fmt: skip
    g.add_argument("--cg-recycle", type=int, default=None, help="CG Krylov recycling: "
                   f"directions kept per iteration, 0 = off (default: {u.cg_recycle})")  # fmt: skip
    g.add_argument("--set", action="append", default=None, metavar="SECTION.FIELD=VALUE",
                   help="set any field of the RunConfig after --config, Table I and the flags "
                   "(repeatable): e.g. update.other_heads=copies, critic.history=diff, "
                   "schedule=jacobi; parsed by the field's type "
                   "(default: no overrides)")  # fmt: skip
    g = p.add_argument_group("faults")
    g.add_argument("--resume", action="store_true", help="continue the run in --run-dir from "
                   "the last iteration every process completed (its config.json is the base; "
                   "only --iterations, the timeouts and --tensorboard may change)")  # fmt: skip
    g.add_argument("--overwrite", action="store_true", help="start afresh in a --run-dir "
                   "that holds a run, replacing its returns, checkpoints and metrics "
                   "(without it, or --resume, matrpo-run refuses such a directory)")  # fmt: skip
    g.add_argument("--step-timeout-s", type=float, default=None, help="env server: wait for "
                   "one step's actions; agents: for an observation "
                   f"(default: {d.step_timeout_s:g})")  # fmt: skip
    g.add_argument("--link-timeout-s", type=float, default=None,
                   help="agents: wait for a neighbour's link or scale message "
                   f"(default: {d.link_timeout_s:g})")  # fmt: skip
    g.add_argument("--start-timeout-s", type=float, default=None,
                   help="every process: wait for its peers' tokens at start "
                   f"(default: {d.start_timeout_s:g})")  # fmt: skip
    g = p.add_argument_group("run")
    g.add_argument("--run-dir", type=Path, required=True, help="directory for every output")
    g.add_argument("--run-id", default=None, help="names the key space matrpo/<run_id>/ "
                   "(default: the run dir's name, sanitised; with --resume, the run's "
                   "own)")  # fmt: skip
    g.add_argument("--config", type=Path, default=None, help="a RunConfig JSON to start from "
                   "(default: none: RunConfig's defaults, with Table I's "
                   "where it applies)")  # fmt: skip
    g.add_argument("--listen", default=None, help="endpoint of the embedded router, e.g. "
                   "tcp/127.0.0.1:7447 (default: a free port on 127.0.0.1)")  # fmt: skip
    g.add_argument("--connect", default=None, help="use the external Zenoh router at this "
                   "endpoint instead of starting one (default: none: start "
                   "an embedded router)")  # fmt: skip
    g.add_argument("--no-auth", action="store_true", help="embedded router without "
                   "authentication and access control (e.g. for a debugging listener)")  # fmt: skip
    g.add_argument("--credentials", type=Path, default=None, help="with --connect: directory "
                   "of per-process credentials written by matrpo-access "
                   "(default: none)")  # fmt: skip
    g.add_argument("--timeout-s", type=float, default=24 * 3600.0,
                   help="stop everything and fail after this many seconds "
                   "(default: %(default)g)")  # fmt: skip
    g.add_argument("--grace-s", type=float, default=10.0,
                   help="on stop, wait this long after SIGTERM before SIGKILL "
                   "(default: %(default)g)")  # fmt: skip
    g.add_argument("--log-level", default="INFO", help="python log level of every process's "
                   "log file "
                   "(default: %(default)s)")  # fmt: skip
    g.add_argument("--write-config", nargs="?", const="", default=None, metavar="FILE",
                   help="only write the config (to FILE, default <run-dir>/config.json) and "
                   "each process's private folder <run-dir>/<name>/, and exit (start the "
                   "processes yourself, e.g. docker-compose)")  # fmt: skip
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=None,
                   help="every process also writes its metrics as TensorBoard scalars under "
                   "<run-dir>/<process>/tb/ (needs the tensorboard extra; "
                   f"default: {'on' if d.tensorboard else 'off'})")  # fmt: skip
    g.add_argument("-v", "--verbose", action="store_true", help="print every log line of the "
                   "launcher on the terminal too, not only warnings and errors")  # fmt: skip
    return p


TASK_ONLY_FLAGS = ("task", "agents", "hunters", "banks", "env_backend")
"""flags that describe the paper's tasks, meaningless with --env (which brings its agents)."""


def sanitise_run_id(name: str) -> str:
    """A valid run id from any directory name (runs of other characters become '-')."""
    text = re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.")
    return text or "run"


TOP_FLAGS = {
    "task": "task",
    "agents": "n_agents",
    "hunters": "hunters",
    "banks": "banks",
    "env_backend": "env_backend",
    "env": "env",
    "env_kwargs": "env_options",
    "iterations": "iterations",
    "episodes": "episodes",
    "steps": "steps",
    "rollout_chunks": "rollout_chunks",
    "seed": "seed",
    "mode": "mode",
    "schedule": "schedule",
    "topology": "topology",
    "step_timeout_s": "step_timeout_s",
    "link_timeout_s": "link_timeout_s",
    "start_timeout_s": "start_timeout_s",
    "tensorboard": "tensorboard",
}
RESUMABLE_CHANGES = {
    "iterations",
    "step_timeout_s",
    "link_timeout_s",
    "start_timeout_s",
    "tensorboard",
}
"""RunConfig fields a resumed run may change: the others define what is computed."""
UPDATE_FLAGS = {
    "admm_activations": "admm_activations",
    "beta": "beta",
    "max_kl": "max_kl",
    "cg_recycle": "cg_recycle",
}


def build_config(args: argparse.Namespace) -> RunConfig:
    """The RunConfig of ``--config`` (or defaults) with every given flag applied."""
    saved = Path(args.run_dir) / "config.json"
    if args.resume and not args.config:
        if not saved.exists():
            raise ValueError(f"--resume: no {saved} (nothing to resume)")
        args.config = saved
    base = RunConfig.load(args.config) if args.config else RunConfig()
    if args.env_kwargs is not None and not (args.env or base.env):
        raise ValueError("--env-kwargs needs --env (the factory they are passed to)")
    if args.env or base.env:
        given = [f"--{a.replace('_', '-')}" for a in TASK_ONLY_FLAGS if getattr(args, a)]
        if given:
            raise ValueError(f"{', '.join(given)}: describe the paper's tasks; --env brings "
                             "its own agents and spaces")  # fmt: skip
    top: dict[str, Any] = {
        f: getattr(args, a) for a, f in TOP_FLAGS.items() if getattr(args, a) is not None
    }
    upd = {f: getattr(args, a) for a, f in UPDATE_FLAGS.items() if getattr(args, a) is not None}
    # a resumed run keeps its key space; a new run is named after its directory
    own = base.run_id if args.resume else sanitise_run_id(Path(args.run_dir).resolve().name)
    top["run_id"] = args.run_id or own
    cfg = dataclasses.replace(base, **top)
    if not args.config:  # a fresh run takes δ/N, K and β of Table I where it lists the task
        cfg = paper_update(cfg)
    cfg = dataclasses.replace(cfg, update=dataclasses.replace(cfg.update, **upd))
    cfg = with_overrides(cfg, args.set or [])
    if cfg.env:  # the agents and their spaces, read off one copy of the env here, once
        from env_server import with_env_spaces

        cfg = with_env_spaces(cfg)
    if args.resume and saved.exists():
        before, after = RunConfig.load(saved).to_dict(), cfg.to_dict()
        changed = sorted(
            k for k in after if before.get(k) != after[k] and k not in RESUMABLE_CHANGES
        )
        if changed:
            raise ValueError(f"--resume cannot change {', '.join(changed)} of {saved}")
    if cfg.tensorboard:
        try:
            tensorboard.check_available()
        except RuntimeError as exc:
            raise ValueError(str(exc)) from None
    return cfg


# ---------------------------------------------------------------------- endpoints


def free_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` on a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a ``tcp/HOST:PORT`` endpoint, None for other protocols."""
    proto, _, rest = endpoint.partition("/")
    if proto != "tcp" or ":" not in rest:
        return None
    host, _, port = rest.rpartition(":")
    try:
        return host.strip("[]"), int(port.split("#")[0])
    except ValueError:
        return None


def accepts(address: tuple[str, int]) -> bool:
    """True if something accepts TCP connections at ``address`` now."""
    try:
        socket.create_connection(address, timeout=0.2).close()
        return True
    except OSError:
        return False


# ---------------------------------------------------------------------- children


@dataclass(eq=False)
class Child:
    """One OS process of the run (its own session / process group)."""

    name: str
    cmd: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    exited_at: float | None = None
    extra_env: dict[str, str] = field(default_factory=dict)
    _log: IO[bytes] | None = field(default=None, repr=False)

    def start(self) -> None:
        private_dir(self.log_path.parent)
        self._log = open_private(self.log_path, "ab")  # 0600; closed in close_log()
        env = dict(os.environ, PYTHONUNBUFFERED="1", **self.extra_env)
        self.proc = subprocess.Popen(
            self.cmd,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
            preexec_fn=_die_with_launcher(),  # noqa: PLW1509 - one libc call, no Python locks
        )
        _LIVE.add(self)
        threading.Thread(target=self._watch, name=f"wait-{self.name}", daemon=True).start()
        log.info("started %s (pid %d): %s", self.name, self.proc.pid, " ".join(self.cmd))

    def _watch(self) -> None:
        assert self.proc is not None
        self.proc.wait()
        self.exited_at = time.monotonic()
        log.info("%s exited (%s)", self.name, self.describe_exit())

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None or self.exited_at is None else self.proc.returncode

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal_group(self, sig: int) -> None:
        """Send ``sig`` to the child's whole process group (it leads its own session)."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, sig)

    def close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def describe_exit(self) -> str:
        code = self.proc.returncode if self.proc is not None else None
        if code is not None and code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}"


_LIVE: set[Child] = set()


def _die_with_launcher() -> Any:
    """A preexec_fn that makes the child get SIGTERM when the launcher dies (Linux
    PR_SET_PDEATHSIG): a SIGKILLed launcher runs no clean-up, and its children lead their own
    sessions, so without this they would run on. None where prctl is unavailable."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(1, signal.SIGTERM, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the launcher died before prctl took effect
            os._exit(143)

    return preexec


def _atexit_guard() -> None:
    """Last resort: SIGKILL every child group still alive when the interpreter exits."""
    for child in list(_LIVE):
        if child.running():
            child.signal_group(signal.SIGKILL)
        child.signal_group(signal.SIGKILL)  # stragglers in the group of an exited leader


atexit.register(_atexit_guard)


def stop_children(children: Sequence[Child], grace_s: float) -> None:
    """SIGTERM each child's group, SIGKILL after ``grace_s``; reap, close logs."""
    for child in children:
        if child.running():
            child.signal_group(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for child in children:
        if child.proc is None:
            continue
        try:
            child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: SIGKILL", child.name, grace_s)
            child.signal_group(signal.SIGKILL)
            child.proc.wait(timeout=10)
        child.signal_group(signal.SIGKILL)  # anything the child left in its group
        child.close_log()
        _LIVE.discard(child)


def module_cmd(target: str) -> list[str]:
    """``python -m target`` or, for a path ending in ``.py``, ``python target``."""
    if target.endswith(".py"):
        return [sys.executable, target]
    return [sys.executable, "-m", target]


def plan_children(
    cfg: RunConfig, run_dir: Path, endpoint: str, level: str, start: int = 0
) -> list[Child]:
    """The env server and the agents (or the central learner), not started; every one starts
    at iteration ``start``."""
    logs = run_dir / "logs"
    common = ["--config", str(run_dir / "config.json"), "--run-dir", str(run_dir)]
    common += ["--connect", endpoint]
    if start:
        common += ["--resume-from", str(start)]
    env_cmd = [*module_cmd(ENV_MODULE), *common, "--log-level", level]
    children = [Child("env_server", env_cmd, logs / "env_server.log")]
    if cfg.mode.is_central:
        learner, ids = module_cmd(os.environ.get(CENTRAL_MODULE_ENV) or CENTRAL_MODULE), False
    else:
        learner, ids = module_cmd(os.environ.get(AGENT_MODULE_ENV) or AGENT_MODULE), True
    for q, name in enumerate(cfg.learner_names()):
        cmd = [*learner, *common, *(["--id", str(q)] if ids else [])]
        children.append(Child(name, cmd, logs / f"{name}.log"))
    return children


# ---------------------------------------------------------------------- the run


class Progress:
    """A tqdm bar over iterations, fed by tailing returns.jsonl."""

    def __init__(self, path: Path, total: int, disable: bool, initial: int = 0) -> None:
        self.path = path
        self.offset = path.stat().st_size if initial and path.exists() else 0
        self.done = initial
        self.bar = tqdm(total=total, initial=initial, desc="iterations", unit="it", disable=disable)

    def update(self) -> None:
        """Consume the complete lines appended since the last call."""
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                chunk = f.read()
        except FileNotFoundError:
            return
        end = chunk.rfind(b"\n")
        if end < 0:
            return
        self.offset += end + 1
        for raw in chunk[: end + 1].splitlines():
            try:
                row = json.loads(raw)
            except ValueError:
                continue
            self.done += 1
            self.bar.update(1)
            self.bar.set_postfix(team_return=f"{row.get('team_return', float('nan')):.3f}")

    def close(self) -> None:
        self.bar.close()


def plan_router(listen: str, run_dir: Path, level: str, access: Path | None = None) -> Child:
    """The embedded router process, not started (``access``: its auth + ACL config)."""
    cmd = [*module_cmd(ROUTER_MODULE), "--listen", listen, "--log-level", level]
    if access is not None:
        cmd += ["--access", str(access)]
    return Child("router", cmd, run_dir / "logs" / "router.log")


def give_credentials(children: Sequence[Child], directory: Path) -> None:
    """Point each child at its own credentials file (user name = process name)."""
    for child in children:
        path = credentials_file(directory, child.name)
        if not path.exists():
            raise LaunchError(f"no credentials for {child.name} in {directory}")
        child.extra_env[CREDENTIALS_ENV] = str(path)


def start_router(router: Child, listen: str) -> None:
    """Start the embedded router and wait (bounded) until it accepts connections."""
    address = tcp_address(listen)
    if address is None:
        raise LaunchError(f"--listen must be tcp/HOST:PORT, got {listen!r}")
    router.start()
    deadline = time.monotonic() + ROUTER_READY_S
    while not accepts(address):
        if not router.running():
            raise LaunchError(
                f"router failed ({router.describe_exit()}) on {listen}; see {router.log_path}"
            )
        if time.monotonic() >= deadline:
            raise LaunchError(f"router not accepting on {listen} after {ROUTER_READY_S:.0f} s; "
                              f"see {router.log_path}")  # fmt: skip
        time.sleep(0.05)


def first_failure(children: Sequence[Child]) -> Child | None:
    """The child that exited non-zero first (by exit time), or None."""
    failed = [c for c in children if c.returncode not in (None, 0)]
    return min(failed, key=lambda c: c.exited_at or 0.0) if failed else None


SETTLE_S = 10.0
"""after the first failure, how long the other processes get to stop on their own."""


def last_error(log_path: Path) -> str | None:
    """The message of the last ERROR record in a process's log (None if there is none)."""
    try:
        with open(log_path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 65536))
            tail = f.read().decode(errors="replace")
    except OSError:
        return None
    for line in reversed(tail.splitlines()):
        head, sep, message = line.partition(" ERROR ")
        if sep and not head.startswith(" "):
            return message.strip()
    return None


def failure_report(failed: Child, children: Sequence[Child]) -> str:
    """Which process failed first and how (with its last logged error), then the others."""
    why = last_error(failed.log_path)
    text = f"{failed.name} failed ({failed.describe_exit()}"
    text += f": {why}); see {failed.log_path}" if why else f"); see {failed.log_path}"
    for c in children:
        if c is failed:
            continue
        state = "still running" if c.returncode is None else c.describe_exit()
        reason = last_error(c.log_path) if c.returncode not in (None, 0) else None
        text += f"; {c.name} {state}" + (f": {reason}" if reason else "")
    return text


def supervise(
    children: Sequence[Child], progress: Progress, timeout_s: float, router: Child | None = None
) -> None:
    """Wait until every child exits 0; raise LaunchError on a failure, on the embedded router
    exiting (with any code) before them, or after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        progress.update()
        failed = first_failure(children)
        if failed is not None:
            # the others notice the failure themselves (liveliness, ctl/error, timeouts) and
            # log why; give them a moment to, so their logs name the cause, before stopping them
            settle = time.monotonic() + SETTLE_S
            while any(c.returncode is None for c in children) and time.monotonic() < settle:
                time.sleep(POLL_S)
            raise LaunchError(failure_report(failed, children))
        if all(c.returncode == 0 for c in children):
            progress.update()
            return
        if router is not None and router.returncode is not None:
            raise LaunchError(
                f"router failed ({router.describe_exit()}) during the run; see {router.log_path}"
            )
        if time.monotonic() >= deadline:
            running = ", ".join(c.name for c in children if c.returncode is None)
            raise LaunchError(f"timeout after {timeout_s:g} s; still running: {running}")
        time.sleep(POLL_S)


_STOPPING = threading.Event()


def _raise_interrupted(signum: int, _frame: object) -> None:
    """Signal handler: interrupt the run, but never the clean-up that follows."""
    if _STOPPING.is_set():
        log.warning("%s while stopping: still stopping", signal.Signals(signum).name)
        return
    raise Interrupted(signum)


CONSOLE_FORMAT = "matrpo-run: %(levelname)s %(message)s"


def _setup_logging(level: str, run_dir: Path, verbose: bool) -> None:
    """``--log-level`` to <run-dir>/logs/launcher.log; to the terminal only warnings and errors
    (all of ``level`` with ``--verbose``), which :func:`main` routes through the progress bar."""
    path = private_dir(run_dir / "logs") / "launcher.log"
    open_private(path, "ab").close()  # created (or made) 0600 before the handler appends to it
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    logging.getLogger("matrpo").addHandler(handler)
    console = logging.StreamHandler()
    console.setFormatter(logging.Formatter(LOG_FORMAT if verbose else CONSOLE_FORMAT))
    logging.root.addHandler(console)
    logging.root.setLevel(level.upper())
    _console_level(verbose)


def _console_level(verbose: bool) -> None:
    """The level of the root logger's console handler(s), also after tqdm replaced them."""
    for handler in logging.root.handlers:
        handler.setLevel(logging.NOTSET if verbose else logging.WARNING)


def launch(cfg: RunConfig, args: argparse.Namespace) -> int:
    """Start and supervise every process of the run; the exit code."""
    run_dir: Path = args.run_dir.resolve()
    returns = run_dir / "env_server" / "returns.jsonl"
    start = 0
    if args.resume:
        start = resume_point(run_dir, cfg.learner_names())
        if start > cfg.iterations:
            log.error("--resume: the run has %d iterations, more than --iterations %d",
                      start, cfg.iterations)  # fmt: skip
            return ExitCode.USAGE
        truncate_jsonl(returns, start)
        tqdm.write(f"matrpo-run: resuming {run_dir} at iteration {start} of {cfg.iterations}",
                   file=sys.stdout)  # fmt: skip
        log.info("resuming at iteration %d", start)
    else:
        returns.unlink(missing_ok=True)
    cfg.save(run_dir / "config.json")
    listen = args.listen or free_endpoint()
    endpoint = args.connect or listen
    level = args.log_level.upper()
    key_prefix = f"matrpo/{cfg.run_id}/"
    where = f"external router {endpoint}" if args.connect else f"embedded router on {listen}"
    if args.connect:
        where += ", with credentials" if args.credentials else ""
    elif not args.no_auth:
        where += " (authenticated, access control)"
    tqdm.write(f"matrpo-run: key prefix {key_prefix} | {where} | {cfg.agents} agents, "
               f"mode {cfg.mode} | run dir {run_dir}", file=sys.stdout)  # fmt: skip
    log.info("key prefix %s, %s, config %s", key_prefix, where, run_dir / "config.json")
    children: list[Child] = []
    router: Child | None = None
    progress = Progress(returns, cfg.iterations, disable=args.no_progress, initial=start)
    try:
        # each child gets its own file or none: never an inherited one (a client presenting
        # credentials to a router without usrpwd is refused)
        os.environ.pop(CREDENTIALS_ENV, None)
        creds = args.credentials.resolve() if args.credentials else None
        access = None
        if not args.connect and not args.no_auth:
            creds, access = write_run_access(cfg, run_dir / "credentials")
        if not args.connect:
            router = plan_router(listen, run_dir, level, access)
            start_router(router, listen)
        children = plan_children(cfg, run_dir, endpoint, level, start)
        if creds is not None:
            give_credentials(children, creds)
        for child in children:
            child.start()
        supervise(children, progress, args.timeout_s, router)
    except LaunchError as exc:
        log.error("run failed: %s", exc)
        return ExitCode.FAILURE
    except OSError as exc:  # e.g. a log file or the interpreter could not be opened
        log.error("run failed: %s", exc)
        return ExitCode.FAILURE
    except (Interrupted, KeyboardInterrupt) as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        log.error("interrupted (%s): stopping every process", signal.Signals(signum).name)
        return signal_exit_code(signum)
    finally:
        _STOPPING.set()
        progress.close()
        stop_children(children, args.grace_s)
        if router is not None:
            stop_children([router], args.grace_s)
    out = plot_learning_curve(
        returns,
        run_dir / "learning_curve.png",
        title=cfg.run_id,
        random_returns=random_reference(cfg, run_dir),
        metrics=learner_metrics(cfg, run_dir),
        max_kl=cfg.update.max_kl,
    )
    rows = read_returns(returns)
    last = rows[-1]["team_return"] if rows else float("nan")
    log.info("run complete: %d iterations, last team return %.4f, %s", len(rows), last, out)
    tqdm.write(f"matrpo-run: done: {len(rows)} iterations, last team return {last:.4f} | "
               f"learning curve {out} | logs {run_dir / 'logs'}", file=sys.stdout)  # fmt: skip
    return ExitCode.OK


RANDOM_FILE = "random_returns.json"
"""the random policy's team return per iteration, computed once per run (task, size, seed)."""


def random_reference(cfg: RunConfig, run_dir: Path) -> list[float] | None:
    """The uniform-random policy's team return per iteration of ``cfg`` (the plot's reference
    line), from ``run_dir/random_returns.json`` when it was computed for the same task (or env
    factory), size and seed, else computed now and stored there (about 0.03 s per 10k steps
    on navigation N = 3, 0.3 s on treasure 9 + 3: minutes for a paper-size treasure run).
    None, with a warning, when it cannot be computed: the run's plot goes without the line."""
    from env_server.random_policy import random_team_returns

    key = {
        "task": cfg.task,
        "factory": cfg.env,  # two env factories may take the same keyword arguments
        "env": cfg.env_kwargs(),
        "backend": cfg.env_backend,
        "seed": cfg.seed,
        "episodes": cfg.episodes,
        "steps": cfg.steps,
        "iterations": cfg.iterations,
    }
    path = run_dir / RANDOM_FILE
    with contextlib.suppress(OSError, ValueError, KeyError):
        stored = json.loads(path.read_text())
        if stored["key"] == key:
            return [float(v) for v in stored["team_return"]]
    log.info("the random policy's reference: %d iterations of %d steps", cfg.iterations,
             cfg.samples)  # fmt: skip
    try:
        returns = [team for team, _ in random_team_returns(cfg)]
        atomic_write(path, json.dumps({"key": key, "team_return": returns}).encode(), PUBLIC_FILE)
    except Exception as exc:  # the run itself is done: a missing line must not fail it
        log.warning("no random-policy line in the plot: %s", exc)
        return None
    return returns


def learner_metrics(cfg: RunConfig, run_dir: Path) -> dict[str, list[dict]]:
    """Each learner's metrics.jsonl rows that this host has (a learner elsewhere: none)."""
    out = {}
    for name in cfg.learner_names():
        path = run_dir / name / "metrics.jsonl"
        with contextlib.suppress(OSError):
            out[name] = read_returns(path)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """The ``matrpo-run`` console entry point."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = build_config(args)
    except (OSError, ValueError, TypeError) as exc:
        parser.error(str(exc))
    if args.connect and args.listen:
        parser.error("give --listen (embedded router) or --connect (external), not both")
    if args.credentials and not args.connect:
        parser.error("--credentials is for an external router (--connect)")
    if args.listen and is_tls(args.listen):
        parser.error(
            f"--listen {args.listen}: the embedded router serves this host's processes over "
            "tcp/; for TLS between hosts run a router from matrpo-access --tls and --connect "
            "to its tls/ endpoint with --credentials"
        )
    if args.resume and args.overwrite:
        parser.error("give --resume (continue the run) or --overwrite (start it again), not both")
    try:
        held = None if args.resume or args.overwrite else held_run(args.run_dir)
    except (OSError, UnicodeDecodeError) as exc:
        parser.error(f"--run-dir {args.run_dir}: cannot tell what it holds: {exc}")
    run_config = (args.run_dir / "config.json").resolve()
    replaces_config = args.write_config is None or (
        Path(args.write_config or run_config).resolve() == run_config
    )  # compose writes public/config.json beside the run's: that replaces nothing of it
    if held and replaces_config:
        parser.error(
            f"--run-dir {args.run_dir} holds a run ({held}): --resume continues it, "
            "--overwrite starts it again"
        )
    args.run_dir.mkdir(parents=True, exist_ok=True)
    if args.write_config is not None:
        path = Path(args.write_config or args.run_dir / "config.json").resolve()
        cfg.save(path)
        # the folders exist before any process starts: docker mounts each as a volume subpath
        for name in ("env_server", *cfg.learner_names()):
            private_dir(args.run_dir / name)
        tqdm.write(f"matrpo-run: wrote {path} (key prefix matrpo/{cfg.run_id}/, "
                   f"{cfg.agents} agents, mode {cfg.mode})", file=sys.stdout)  # fmt: skip
        return ExitCode.OK
    _setup_logging(args.log_level, args.run_dir, args.verbose)
    previous = on_stop_signals(_raise_interrupted)
    try:
        # log lines are printed above the progress bar instead of through it
        with logging_redirect_tqdm():
            _console_level(args.verbose)
            return launch(cfg, args)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


if __name__ == "__main__":
    sys.exit(main())
