"""Run docker-compose.yml without Docker: each service's command as a local process.

No Docker engine runs on these machines, so the deploy tests read the compose file the way
Compose would (variable interpolation, YAML merge keys, ``depends_on``), then turn each
service into one process:

- the ``eclipse/zenoh`` router becomes the Python router ``python -m bus.router`` with the very
  same arguments (it accepts zenohd's ``--config``, ``--listen`` and ``--no-multicast-scouting``);
- a service built from ./Dockerfile runs its command with ``python`` = this interpreter;
- ``tcp/<service>:<port>`` and ``tcp/0.0.0.0:<port>`` endpoints (``tls/`` alike, the protocol
  kept) go to the address the test
  runs that service at (127.0.0.1 or a network namespace's) and a port the test picks; a client
  endpoint naming a service or a port nobody listens on is an error, as are published ports
  that no listener has;
- paths under a volume's mount point, in the command or the environment, go to a host
  directory (a temporary directory for a named volume, its subdirectory for a long-syntax
  ``volume: {subpath: ...}`` mount, the repository file for a bind mount); a directory of the
  image that only holds mount points (``--run-dir /matrpo/run`` of a client that mounts just
  ``/matrpo/run/agent_0``) goes to a per-service directory of ``plan(image_dir=...)`` holding a
  symbolic link for each of those mount points and nothing else, so the process sees there
  what its container would; any other absolute path is an error, and, as with Docker, a
  process whose mount source does not exist when it starts (a subpath no one-shot step wrote)
  is not started.

Files written by one service for another (the ``access`` step's router config, which names the
router's password dictionary by path) need no extra translation: the compose file mounts them
at the same container path in the writer and in the reader, so the writer's translated
argument is the reader's file too (tests/deploy/test_compose.py checks that the two mounts
agree).

Strict on purpose: a typo in the compose file (a flag, a port, a path, a variable) fails here.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml

from agent_node.inprocess import train_inprocess
from run_contract.config import RunConfig
from tests.procs import stop

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
ROUTER_IMAGE = "eclipse/zenoh"

NAME = r"[A-Za-z_][A-Za-z0-9_]*"
VARIABLE = re.compile(r"\$(?:\$|\{(?P<braced>[^}]*)\}|(?P<plain>" + NAME + "))")
ENDPOINT = re.compile(r"(?P<proto>tcp|tls)/(?P<host>\[[^\]]*\]|[^:/]+):(?P<port>\d+)")
WILDCARD_HOSTS = ("0.0.0.0", "[::]")


class ComposeError(ValueError):
    """The compose file asks for something that could not work (or that we cannot mirror)."""


# ---------------------------------------------------------------------- reading


def interpolate(text: str, env: Mapping[str, str]) -> str:
    """Compose's ``$VAR``, ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``$$``.

    Stricter than Compose: an unset variable without a default is an error, not "".
    """

    def one(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        expr = m.group("plain") or m.group("braced")
        if re.fullmatch(NAME, expr):
            if expr not in env:
                raise ComposeError(f"variable {expr} is not set and has no default")
            return env[expr]
        for op in (":-", "-"):
            name, sep, default = expr.partition(op)
            if sep and re.fullmatch(NAME, name):
                if op == ":-":
                    return env.get(name) or default
                return env.get(name, default)
        raise ComposeError(f"unsupported interpolation ${{{expr}}}")

    return VARIABLE.sub(one, text)


def _substitute(node: Any, env: Mapping[str, str]) -> Any:
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, list):
        return [_substitute(x, env) for x in node]
    if isinstance(node, dict):
        return {k: _substitute(v, env) for k, v in node.items()}
    return node


def load(path: Path = COMPOSE_FILE, variables: Mapping[str, str] | None = None) -> dict:
    """The compose file with YAML anchors/merge keys resolved and variables substituted."""
    data = yaml.safe_load(Path(path).read_text())
    if not isinstance(data, dict) or not isinstance(data.get("services"), dict):
        raise ComposeError(f"{path}: no services")
    return _substitute(data, dict(variables or {}))


def command_of(service: dict) -> list[str]:
    cmd = service.get("command")
    if isinstance(cmd, str):
        raise ComposeError("give commands as lists (no shell word splitting to mirror)")
    if not isinstance(cmd, list) or not cmd:
        raise ComposeError(f"no command: {service}")
    return [str(x) for x in cmd]


def environment_of(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {str(k): str(v) for k, v in env.items()}


def dependencies(service: dict) -> dict[str, str]:
    """``depends_on`` as {service: condition} (the short list form means service_started)."""
    deps = service.get("depends_on") or {}
    if isinstance(deps, list):
        return dict.fromkeys(deps, "service_started")
    return {name: (spec or {}).get("condition", "service_started") for name, spec in deps.items()}


def is_router(service: dict) -> bool:
    return str(service.get("image", "")).split(":")[0] == ROUTER_IMAGE


def container_ports(service: dict) -> list[int]:
    """The container side of each ``ports`` entry ("[ip:]host:container[/tcp]")."""
    out = []
    for entry in service.get("ports") or []:
        text = str(entry).split("/")[0]
        out.append(int(text.rsplit(":", 1)[-1]))
    return out


def start_order(services: dict[str, dict]) -> list[str]:
    """The services in an order that respects depends_on (a cycle or a missing one fails)."""
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name in order:
            return
        if name not in services:
            raise ComposeError(f"depends_on names an unknown service {name!r}")
        if name in visiting:
            raise ComposeError(f"depends_on cycle through {name!r}")
        visiting.add(name)
        for dep in dependencies(services[name]):
            visit(dep)
        visiting.discard(name)
        order.append(name)

    for name in services:
        visit(name)
    return order


# ---------------------------------------------------------------------- translating


@dataclass
class Process:
    """One compose service as a local process."""

    name: str
    argv: list[str]
    env: dict[str, str]
    daemon: bool
    """the router: serves until stopped; every other process must exit 0 by itself."""
    one_shot: bool
    """some service waits for it to complete successfully before starting."""
    host: str
    """the address it runs at (the service's hostname translated)."""
    listens: list[int] = field(default_factory=list)
    """container ports it listens on."""
    mounts: dict[str, Path] = field(default_factory=dict)
    """{container path: host path}; like Docker, each must exist when the process starts."""
    links: dict[Path, Path] = field(default_factory=dict)
    """{link in the service's image directory: host path of the mount point it stands for}."""


def _mount_entry(entry: Any) -> tuple[str, str, str]:
    """(source, target, subpath) of a ``volumes`` entry, short ("source:target[:mode]") or
    long syntax (``type``/``source``/``target`` mappings, ``volume: {subpath: ...}``)."""
    if isinstance(entry, dict):
        kind, source, target = entry.get("type"), entry.get("source"), entry.get("target")
        if kind not in ("volume", "bind") or not source or not target:
            raise ComposeError(f"volume entry {entry!r}: need type volume/bind, source, target")
        subpath = str((entry.get("volume") or {}).get("subpath") or "")
        if subpath and (kind != "volume" or subpath.startswith("/") or ".." in subpath.split("/")):
            raise ComposeError(f"volume entry {entry!r}: subpath must be relative, in a volume")
        return str(source), str(target), subpath
    parts = str(entry).split(":")
    if len(parts) not in (2, 3):
        raise ComposeError(f"volume entry {entry!r}: expected source:target[:mode]")
    return parts[0], parts[1], ""


def _mounts(service: dict, volumes: dict, compose_dir: Path, volume_dirs: dict) -> dict[str, Path]:
    out = {}
    for entry in service.get("volumes") or []:
        source, target, subpath = _mount_entry(entry)
        is_path = source.startswith((".", "/", "~"))
        if (kind_of(entry) == "bind") != is_path:
            # Compose: a bind mounts a path, a volume mount names a declared volume
            raise ComposeError(f"volume entry {entry!r}: a {kind_of(entry)} mount of {source!r}")
        if is_path:
            host = (compose_dir / source).resolve()
            if not host.exists():
                raise ComposeError(f"bind mount source {source} does not exist")
        elif source in volumes:
            # a subpath may not exist yet: a one-shot step may create it (checked at start)
            host = volume_dirs[source] / subpath if subpath else volume_dirs[source]
        else:
            raise ComposeError(f"volume {source!r} is not declared under top-level volumes")
        out[target.rstrip("/")] = host
    return out


def kind_of(entry: Any) -> str:
    """``volume`` or ``bind`` (the short syntax's kind follows from its source)."""
    if isinstance(entry, dict):
        return str(entry.get("type"))
    return "bind" if str(entry).startswith((".", "/", "~")) else "volume"


def mounts_of(compose: dict, name: str, volume_dirs: Mapping[str, Path], compose_dir: Path = ROOT
              ) -> dict[str, Path]:  # fmt: skip
    """{container path: host path} of the mounts of service ``name``."""
    volumes = compose.get("volumes") or {}
    return _mounts(compose["services"][name], volumes, compose_dir, dict(volume_dirs))


def host_path(path: str, mounts: Mapping[str, Path]) -> str:
    """The host path that container path ``path`` stands for, given a service's mounts."""
    return _translate_path(path, dict(mounts), "path")


def _translate_path(
    arg: str,
    mounts: dict[str, Path],
    where: str,
    image: Path | None = None,
    links: dict[Path, Path] | None = None,
) -> str:
    for target in sorted(mounts, key=len, reverse=True):
        if arg == target or arg.startswith(target + "/"):
            return str(mounts[target]) + arg[len(target) :]
    below = [t for t in mounts if t.startswith(arg.rstrip("/") + "/")]
    if image is not None and below:
        # an image directory holding mount points: the service's own copy, links to the mounts
        if links is not None:
            links.update({image / t.lstrip("/"): mounts[t] for t in below})
        return str(image / arg.lstrip("/"))
    raise ComposeError(f"{where}: path {arg} is on no volume of the service")


def plan(
    compose: dict,
    *,
    host_of: Callable[[str], str],
    port_of: Callable[[str, int], int],
    volume_dirs: Mapping[str, Path],
    compose_dir: Path = ROOT,
    python: str = sys.executable,
    image_dir: Path | None = None,
) -> list[Process]:
    """Every service as a Process, in start order.

    ``host_of(service)`` is the address the test runs the service at; ``port_of(service, p)``
    the port that stands for container port ``p`` of that service; ``image_dir / <service>``
    stands for the service's image directories that hold only mount points (none: an error).
    """
    services: dict[str, dict] = compose["services"]
    volumes = compose.get("volumes") or {}
    missing = [v for v in volumes if v not in volume_dirs]
    if missing:
        raise ComposeError(f"no host directory for volumes {missing}")
    awaited = {
        dep
        for s in services.values()
        for dep, cond in dependencies(s).items()
        if cond == "service_completed_successfully"
    }
    # first pass: who listens on which container port (endpoints on a wildcard host)
    listens: dict[str, list[int]] = {}
    for name, svc in services.items():
        for arg in command_of(svc):
            m = ENDPOINT.fullmatch(arg)
            if m and m["host"] in WILDCARD_HOSTS:
                listens.setdefault(name, []).append(int(m["port"]))
        for port in container_ports(svc):
            if port not in listens.get(name, []):
                raise ComposeError(f"{name} publishes container port {port}, nothing listens")

    processes = []
    for name in start_order(services):
        svc = services[name]
        mounts = _mounts(svc, volumes, compose_dir, dict(volume_dirs))
        image = image_dir / name if image_dir is not None else None
        links: dict[Path, Path] = {}
        argv = []
        for arg in command_of(svc):
            m = ENDPOINT.fullmatch(arg)
            if m:
                host, port = m["host"], int(m["port"])
                proto = m["proto"]
                if host in WILDCARD_HOSTS:
                    arg = f"{proto}/{host_of(name)}:{port_of(name, port)}"
                elif host in services:
                    if port not in listens.get(host, []):
                        raise ComposeError(
                            f"{name} connects to {host}:{port}, but {host} listens on "
                            f"{listens.get(host, [])}"
                        )
                    arg = f"{proto}/{host_of(host)}:{port_of(host, port)}"
                else:
                    raise ComposeError(f"{name}: endpoint {arg} names no service")
            elif arg.startswith("/"):
                arg = _translate_path(arg, mounts, name, image, links)
            argv.append(arg)
        if is_router(svc):
            argv = [python, "-m", "bus.router", *argv]
        elif "build" in svc:
            if argv[0] != "python":
                raise ComposeError(f"{name}: the image's commands start with python, got {argv}")
            argv = [python, *argv[1:]]
        else:
            raise ComposeError(f"{name}: neither the router image nor built from the Dockerfile")
        # container paths in the environment (e.g. a credentials file) move like arguments
        env = {
            k: _translate_path(v, mounts, f"{name} ${k}") if v.startswith("/") else v
            for k, v in environment_of(svc).items()
        }
        processes.append(
            Process(
                name,
                argv,
                env,
                daemon=is_router(svc),
                one_shot=name in awaited,
                host=host_of(name),
                listens=listens.get(name, []),
                mounts=mounts,
                links=links,
            )
        )
    return processes


def with_tls(compose_data: dict, extra_hosts: tuple[str, ...] = ()) -> dict:
    """``compose_data`` switched to TLS as docs/deployment.md says: the ``access`` step gets
    ``--tls --tls-host zenohd`` (plus ``--tls-host H`` for each of ``extra_hosts``: names other
    hosts dial), and every ``tcp/`` endpoint of a command becomes ``tls/``. A new dict."""
    data = json.loads(json.dumps(compose_data))
    services = data["services"]
    access = services["access"]["command"]
    access += ["--tls", "--tls-host", "zenohd"]
    for host in extra_hosts:
        access += ["--tls-host", host]
    for svc in services.values():
        svc["command"] = [
            "tls/" + arg[4:] if ENDPOINT.fullmatch(str(arg)) and str(arg).startswith("tcp/")
            else arg
            for arg in command_of(svc)
        ]  # fmt: skip
    return data


def with_env(compose_data: dict, factory: str, kwargs: dict) -> dict:
    """``compose_data`` training an env factory as docs/deployment.md says: in the ``config``
    step, ``--task navigation --agents N`` becomes ``--env FACTORY --env-kwargs JSON``. A new
    dict (the agent services stay: the env must have as many agents)."""
    data = json.loads(json.dumps(compose_data))
    cmd = command_of(data["services"]["config"])
    at = cmd.index("--task")
    if cmd[at : at + 3 : 2] != ["--task", "--agents"]:
        raise ComposeError(f"the config step no longer has --task X --agents N: {cmd}")
    cmd[at : at + 4] = ["--env", factory, "--env-kwargs", json.dumps(kwargs)]
    data["services"]["config"]["command"] = cmd
    return data


# ---------------------------------------------------------------------- running


def start(
    p: Process,
    log: Path,
    *,
    prefix: list[str] | None = None,
    base_env: Mapping[str, str] | None = None,
) -> subprocess.Popen:
    """Start one process (own session, output to ``log``); stop it with :func:`stop`."""
    # Docker refuses to start a container whose mount source (e.g. a volume subpath that a
    # one-shot step was to create) does not exist
    missing = [str(h) for h in p.mounts.values() if not h.exists()]
    if missing:
        raise ComposeError(f"{p.name}: mount sources missing at start: {missing}")
    for link, target in p.links.items():  # the mount points of its image directories
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.is_symlink():
            link.symlink_to(target, target_is_directory=True)
    env0 = dict(base_env if base_env is not None else os.environ)
    with open(log, "wb") as out:
        return subprocess.Popen(
            [*(prefix or []), *p.argv],
            env={**env0, **p.env},
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


@dataclass
class Outcome:
    codes: dict[str, int | None]
    logs: dict[str, Path]

    def tail(self, name: str, lines: int = 30) -> str:
        text = self.logs[name].read_text(errors="replace").splitlines()
        return f"--- {name} (exit {self.codes.get(name)}) ---\n" + "\n".join(text[-lines:])

    def report(self) -> str:
        return "\n".join(self.tail(n) for n in self.logs)


def run(
    processes: list[Process],
    log_dir: Path,
    *,
    timeout_s: float,
    prefix: Callable[[Process], list[str]] = lambda p: [],
    base_env: Mapping[str, str] | None = None,
    stop_on_failure: bool = True,
) -> Outcome:
    """Start the processes in order (one-shot ones run to completion first) and wait, bounded
    by ``timeout_s`` in total, until every non-daemon one exits; then stop the daemons.

    Every process is stopped in ``finally``, whatever happens. A failed one-shot, a dead
    daemon or (``stop_on_failure``) any process exiting non-zero ends the wait early.
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    env0 = dict(base_env if base_env is not None else os.environ)
    started: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    codes: dict[str, int | None] = {}
    deadline = time.monotonic() + timeout_s
    try:
        for p in processes:
            logs[p.name] = log_dir / f"{p.name}.log"
            started[p.name] = start(p, logs[p.name], prefix=prefix(p), base_env=env0)
            if p.one_shot:
                try:
                    codes[p.name] = started[p.name].wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    codes[p.name] = None
                if codes[p.name] != 0:
                    return Outcome(codes, logs)
        jobs = [p.name for p in processes if not p.daemon and not p.one_shot]
        while time.monotonic() < deadline:
            for name in jobs:
                codes[name] = started[name].poll()
            if all(codes[n] is not None for n in jobs):
                break
            if stop_on_failure and any(codes[n] for n in jobs):
                break
            if any(started[p.name].poll() is not None for p in processes if p.daemon):
                break  # the router died: nothing can finish
            time.sleep(0.2)
        for name in jobs:
            codes[name] = started[name].poll()
    finally:
        for name in reversed(list(started)):
            stop(started[name])
        for p in processes:
            if p.daemon and p.name in started:
                codes[p.name] = started[p.name].returncode
    return Outcome(codes, logs)


# ---------------------------------------------------------------------- checking a run

SHORT = {  # compose variables for a short training: 2 tiny iterations
    "MATRPO_ITERATIONS": "2",
    "MATRPO_EPISODES": "4",
    "MATRPO_STEPS": "20",
    "MATRPO_ADMM_ACTIVATIONS": "6",
    "MATRPO_SEED": "5",
    "MATRPO_RUN_ID": "compose-test",
}


def agent_services(compose_data: dict) -> dict[str, int]:
    """{service: agent id} of the services that run agent_node.process."""
    out = {}
    for name, svc in compose_data["services"].items():
        cmd = command_of(svc)
        if "agent_node.process" in cmd:
            out[name] = int(cmd[cmd.index("--id") + 1])
    return out


def check_short_training(run_dir: Path, compose_data: dict) -> None:
    """The run directory holds the SHORT training of every agent service, and its agents'
    parameters are those of the in-process reference run of the same config."""
    cfg = RunConfig.load(run_dir / "public" / "config.json")
    # the compose variables reached the config step
    assert (cfg.run_id, cfg.iterations, cfg.episodes, cfg.steps, cfg.seed) == (
        "compose-test", 2, 4, 20, 5
    )  # fmt: skip
    assert cfg.update.admm_activations == 6
    assert cfg.agents == len(agent_services(compose_data))
    rows = [json.loads(x) for x in (run_dir / "env_server" / "returns.jsonl").open()]
    assert [r["iteration"] for r in rows] == [0, 1]
    torch.set_num_threads(1)
    reference = train_inprocess(cfg)
    for q in range(cfg.agents):
        metrics = (run_dir / f"agent_{q}" / "metrics.jsonl").read_text().splitlines()
        assert len(metrics) == 2, q
        state = torch.load(run_dir / f"agent_{q}" / "checkpoint.pt", weights_only=True)
        assert state["iteration"] == 2
        theta = torch.cat([t.reshape(-1) for t in state["policy"].values()])
        assert torch.allclose(theta, reference[q].theta, atol=1e-5, rtol=0), q
        assert not torch.equal(theta, torch.zeros_like(theta))
