"""docker-compose.yml, exercised without Docker: each service's command (with its variables,
endpoints, ports, volumes and environment) runs as a local process on 127.0.0.1, the zenohd
router replaced by the Python router given the same arguments and the same mounted config
file; a short training completes and leaves its outputs in the run-volume directory."""

from __future__ import annotations

import copy
import json
import re
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from bus import Bus, obs_key
from bus.access import CREDENTIALS_ENV, PASSWORDS_FILE, load_credentials
from run_contract.config import RunConfig
from tests.procs import deliver, free_port, leftovers, port_open, wait_until

from . import compose
from .compose import SHORT, ComposeError, agent_services, check_short_training
from .test_lock import DEV as DEV_LOCK
from .test_lock import pins

RUN_TIMEOUT_S = 180.0
CLIENTS = ("env_server", "agent_0", "agent_1", "agent_2")


def local_plan(data, tmp_path):
    ports: dict[tuple[str, int], int] = {}

    def port_of(service, port):
        return ports.setdefault((service, port), free_port())

    volume_dirs = {name: tmp_path / f"volume-{name}" for name in data.get("volumes") or {}}
    for d in volume_dirs.values():
        d.mkdir()
    processes = compose.plan(
        data,
        host_of=lambda _name: "127.0.0.1",
        port_of=port_of,
        volume_dirs=volume_dirs,
        image_dir=tmp_path / "images",
    )
    return processes, volume_dirs


def test_compose_services_run_as_local_processes_and_train(tmp_path):
    data = compose.load(variables=SHORT)
    processes, volume_dirs = local_plan(data, tmp_path)
    by_name = {p.name: p for p in processes}
    assert set(by_name) == {"zenohd", "config", "access", *CLIENTS}
    # the router is the official image at the release of the locked Python package
    image = data["services"]["zenohd"]["image"]
    assert image == f"eclipse/zenoh:{pins(DEV_LOCK)['eclipse-zenoh']}", image
    router = by_name["zenohd"]
    assert router.daemon and by_name["config"].one_shot and by_name["access"].one_shot
    # the router's only config file is the one the access step generates in its volume
    generated = str(volume_dirs["access"] / "router" / "zenohd.json5")
    assert router.argv[router.argv.index("--config") + 1] == generated

    outcome = compose.run(processes, tmp_path / "logs", timeout_s=RUN_TIMEOUT_S)
    try:
        assert all(outcome.codes[p.name] == 0 for p in processes), outcome.report()
        assert len(agent_services(data)) == 3
        check_short_training(volume_dirs["run"], data)
        # every process's folder is private: 0700, its files 0600 (config.json readable)
        for name in CLIENTS:
            folder = volume_dirs["run"] / name
            assert stat.S_IMODE(folder.stat().st_mode) == 0o700, name
            files = [f for f in folder.rglob("*") if f.is_file()]
            assert files and {stat.S_IMODE(f.stat().st_mode) for f in files} == {0o600}, name
        config_mode = (volume_dirs["run"] / "public" / "config.json").stat().st_mode
        assert stat.S_IMODE(config_mode) & 0o444 == 0o444
        # the training went through a router enforcing authentication and the policy
        router_log = outcome.logs["zenohd"].read_text()
        assert "access control on (default deny" in router_log, router_log
        assert "authentication on" in router_log, router_log
        acl = json.loads(zenoh.Config.from_file(generated).get_json("access_control"))
        assert {s["id"] for s in acl["subjects"]} == set(CLIENTS)
        # every client presented its own credentials file, and no password reached a log
        for name in CLIENTS:
            assert load_credentials(by_name[name].env[CREDENTIALS_ENV])["user"] == name
        passwords = (volume_dirs["access"] / "router" / PASSWORDS_FILE).read_text()
        secrets = [line.split(":", 1)[1] for line in passwords.splitlines()]
        assert len(secrets) == len(CLIENTS)
        logs = "".join(path.read_text(errors="replace") for path in outcome.logs.values())
        assert not any(secret in logs for secret in secrets)
    finally:
        assert leftovers(str(tmp_path)) == []


def test_compose_switched_to_tls_as_documented_trains(tmp_path):
    """docs/deployment.md's TLS edit of the compose file (``compose.with_tls``): the access
    step writes a per-run CA, the router listens on tls/ with its certificate, every client
    dials tls/ with only the CA, and the short training completes as over TCP."""
    data = compose.with_tls(compose.load(variables=SHORT))
    processes, volume_dirs = local_plan(data, tmp_path)
    by_name = {p.name: p for p in processes}
    for name in ("zenohd", *CLIENTS):
        assert any(a.startswith("tls/127.0.0.1:") for a in by_name[name].argv), name
    outcome = compose.run(processes, tmp_path / "logs", timeout_s=RUN_TIMEOUT_S)
    try:
        assert all(outcome.codes[p.name] == 0 for p in processes), outcome.report()
        check_short_training(volume_dirs["run"], data)
        router_dir = volume_dirs["access"] / "router"
        conf = zenoh.Config.from_file(str(router_dir / "zenohd.json5"))
        tls = json.loads(conf.get_json("transport/link/tls"))
        # the router reads its key at the container path the access step wrote it to
        assert tls["listen_private_key"] == str(router_dir / "router_key.pem")
        assert "listening on tls/127.0.0.1:" in outcome.logs["zenohd"].read_text()
        for name in CLIENTS:
            assert "root_ca" in load_credentials(by_name[name].env[CREDENTIALS_ENV]), name
    finally:
        assert leftovers(str(tmp_path)) == []


def test_compose_trains_an_env_factory_as_documented(tmp_path):
    """docs/deployment.md's edit for your own environment: the config step reads the env's
    agents and spaces into config.json, and the services train it unchanged."""
    spread = "mpe2.simple_spread.simple_spread:parallel_env"
    data = compose.with_env(compose.load(variables=SHORT), spread, {"N": 3, "max_cycles": 25})
    processes, volume_dirs = local_plan(data, tmp_path)
    outcome = compose.run(processes, tmp_path / "logs", timeout_s=RUN_TIMEOUT_S)
    try:
        assert all(outcome.codes[p.name] == 0 for p in processes), outcome.report()
        check_short_training(volume_dirs["run"], data)
        cfg = RunConfig.load(volume_dirs["run"] / "public" / "config.json")
        assert cfg.env == spread and [s.obs_dim for s in cfg.env_spaces] == [18] * 3
    finally:
        assert leftovers(str(tmp_path)) == []


def test_compose_router_refuses_bad_credentials_and_enforces_the_policy(tmp_path):
    """The router as the compose file starts it (the access step's config, the harness's Python
    router): no credentials, a wrong password or an unknown user are refused at open; with its
    own credentials agent_1 receives its observation but not agent_0's."""
    data = compose.load(variables=SHORT)
    processes, _ = local_plan(data, tmp_path)
    by_name = {p.name: p for p in processes}
    logs = tmp_path / "logs"
    steps = compose.run([by_name["config"], by_name["access"]], logs, timeout_s=90)
    assert steps.codes == {"config": 0, "access": 0}, steps.report()
    router = by_name["zenohd"]
    endpoint = router.argv[router.argv.index("--listen") + 1]
    port = int(endpoint.rsplit(":", 1)[1])
    creds = {n: load_credentials(by_name[n].env[CREDENTIALS_ENV]) for n in CLIENTS}
    run_id = SHORT["MATRPO_RUN_ID"]
    obs0, obs1 = obs_key(run_id, 0), obs_key(run_id, 1)
    proc = compose.start(router, logs / "zenohd.log")
    try:
        assert wait_until(lambda: port_open(port) or proc.poll() is not None, 20)
        assert proc.poll() is None, (logs / "zenohd.log").read_text()
        wrong = {"user": "agent_0", "password": creds["agent_1"]["password"]}
        for auth in (wrong, {}, {"user": "nobody", "password": "x"}):
            t0 = time.monotonic()
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                Bus.client(endpoint, name="bad", **auth).open()
            assert time.monotonic() - t0 < 5  # refused at once, not a timeout
        with (
            Bus.client(endpoint, name="env_server", **creds["env_server"]).open() as env,
            Bus.client(endpoint, name="agent_0", **creds["agent_0"]).open() as a0,
            Bus.client(endpoint, name="agent_1", **creds["agent_1"]).open() as a1,
        ):
            a1.subscribe(obs0)  # another agent's observation key
            a1.subscribe(obs1)  # its own: the positive control for agent_1
            a0.subscribe(obs0)
            deliver(env, obs0, a0, first_s=10)
            deliver(env, obs1, a1, first_s=10)
            assert a0.pending(obs0) == 5 and a1.pending(obs1) == 5
            assert a1.pending(obs0) == 0
        assert proc.poll() is None, "router died during the test"
    finally:
        compose.stop(proc)
    assert proc.returncode == 0  # a clean stop on SIGTERM
    assert leftovers(str(tmp_path)) == []


def test_each_container_sees_only_its_own_credentials(tmp_path):
    """Container paths agree across services: the router reads its config and dictionary where
    the access step writes them, each client's $MATRPO_CREDENTIALS is its own user's file, and
    no client mounts the router's directory or another client's."""
    data = compose.load(variables={})
    volume_dirs = {name: tmp_path / name for name in data["volumes"]}
    access_cmd = compose.command_of(data["services"]["access"])
    access_mounts = compose.mounts_of(data, "access", volume_dirs)
    out = Path(compose.host_path(access_cmd[access_cmd.index("--out") + 1], access_mounts))
    assert "--per-process-dirs" in access_cmd
    dictionary = access_cmd[access_cmd.index("--dictionary-path") + 1]
    router_cmd = compose.command_of(data["services"]["zenohd"])
    router_mounts = compose.mounts_of(data, "zenohd", volume_dirs)
    # the same container path names the same host file in the access step and the router
    assert compose.host_path(dictionary, access_mounts) == str(out / "router" / PASSWORDS_FILE)
    assert compose.host_path(dictionary, router_mounts) == str(out / "router" / PASSWORDS_FILE)
    config = router_cmd[router_cmd.index("--config") + 1]
    assert compose.host_path(config, router_mounts) == str(out / "router" / "zenohd.json5")
    assert [str(h) for h in router_mounts.values()] == [str(out / "router")]
    clients = ["env_server", *sorted(agent_services(data))]
    for name in clients:
        mounts = compose.mounts_of(data, name, volume_dirs)
        env = compose.environment_of(data["services"][name])
        assert compose.host_path(env[CREDENTIALS_ENV], mounts) == str(out / name / f"{name}.json")
        under_access = [h for h in mounts.values() if h.is_relative_to(out)]
        assert under_access == [out / name], (name, mounts)
    # every client waits for the access step (directly: its subpath must exist at start)
    for name in [*clients, "zenohd"]:
        deps = compose.dependencies(data["services"][name])
        assert deps.get("access") == "service_completed_successfully", name


def test_agent_services_match_the_number_of_agents():
    data = compose.load(variables={})
    ids = agent_services(data)
    cmd = compose.command_of(data["services"]["config"])
    assert sorted(ids.values()) == list(range(int(cmd[cmd.index("--agents") + 1])))
    assert [f"agent_{q}" for q in sorted(ids.values())] == sorted(ids)


def test_defaults_give_a_plan_without_variables(tmp_path):
    """Every variable has a default: `docker compose up` works with none set."""
    processes, _ = local_plan(compose.load(variables={}), tmp_path)
    config = next(p for p in processes if p.name == "config")
    assert config.argv[config.argv.index("--iterations") + 1] == "20"


def test_each_container_sees_only_its_own_run_folder(tmp_path):
    """Of the run volume, the env server and each agent mount only their own folder
    (read-write) and public/ (read-only, config.json): no client mounts another's folder, the
    volume's root or anything that holds another's; the config step writes config.json to
    public/ and creates every folder (a subpath must exist when its container starts)."""
    data = compose.load(variables={})
    volume_dirs = {name: tmp_path / name for name in data["volumes"]}
    run = volume_dirs["run"]
    config_cmd = compose.command_of(data["services"]["config"])
    config_mounts = compose.mounts_of(data, "config", volume_dirs)
    written = config_cmd[config_cmd.index("--write-config") + 1]
    assert compose.host_path(written, config_mounts) == str(run / "public" / "config.json")
    clients = ["env_server", *sorted(agent_services(data))]
    for name in [*clients, "access"]:
        svc = data["services"][name]
        mounts = compose.mounts_of(data, name, volume_dirs)
        cmd = compose.command_of(svc)
        config = cmd[cmd.index("--config") + 1]
        assert compose.host_path(config, mounts) == str(run / "public" / "config.json"), name
        own = {run / "public"} | ({run / name} if name in clients else set())
        under_run = {h for h in mounts.values() if h.is_relative_to(run)}
        assert under_run == own, (name, mounts)
        for entry in svc["volumes"]:
            if isinstance(entry, dict) and entry["source"] == "run":
                public = entry["volume"]["subpath"] == "public"
                assert bool(entry.get("read_only")) == public, (name, entry)
    for name in clients:  # where the process writes is its own folder
        mounts = compose.mounts_of(data, name, volume_dirs)
        cmd = compose.command_of(data["services"][name])
        inside = f"{cmd[cmd.index('--run-dir') + 1]}/{name}/checkpoint.pt"
        assert compose.host_path(inside, mounts) == str(run / name / "checkpoint.pt"), name
    # in the harness the run dir is the service's image directory: links to its mounts only
    (tmp_path / "plan").mkdir()
    processes, volume_dirs = local_plan(compose.load(variables={}), tmp_path / "plan")
    for p in processes:
        if p.name in clients:
            assert sorted(p.links.values()) == [volume_dirs["run"] / p.name], p.links


def test_config_step_creates_every_folder_private(tmp_path):
    data = compose.load(variables=SHORT)
    processes, volume_dirs = local_plan(data, tmp_path)
    config = next(p for p in processes if p.name == "config")
    outcome = compose.run([config], tmp_path / "logs", timeout_s=60)
    assert outcome.codes == {"config": 0}, outcome.report()
    run = volume_dirs["run"]
    names = ["env_server", *sorted(agent_services(data))]
    assert sorted(p.name for p in run.iterdir()) == sorted(["public", *names])
    for name in names:
        assert stat.S_IMODE((run / name).stat().st_mode) == 0o700, name
    assert stat.S_IMODE((run / "public" / "config.json").stat().st_mode) & 0o444 == 0o444


def test_environment_paths_on_a_volume_are_translated(tmp_path):
    def edit(services):
        services["agent_0"]["environment"] = {"MATRPO_CREDENTIALS": "/matrpo/run/agent_0/a.json"}

    processes, volume_dirs = local_plan(_mutated(edit), tmp_path)
    agent = next(p for p in processes if p.name == "agent_0")
    assert agent.env["MATRPO_CREDENTIALS"] == str(volume_dirs["run"] / "agent_0" / "a.json")


@pytest.mark.slow
def test_a_fourth_agent_as_the_readme_says(tmp_path):
    """README: copy agent_2 to agent_3, with agent_3 for agent_2 and --id 3, and set
    MATRPO_AGENTS=4 (the access step then writes agent_3's credentials too)."""
    data = compose.load(variables={**SHORT, "MATRPO_AGENTS": "4"})

    def renamed(node):
        if isinstance(node, str):
            return node.replace("agent_2", "agent_3")
        if isinstance(node, list):
            return [renamed(x) for x in node]
        if isinstance(node, dict):
            return {k: renamed(v) for k, v in node.items()}
        return node

    agent_3 = renamed(copy.deepcopy(data["services"]["agent_2"]))
    cmd = agent_3["command"]
    cmd[cmd.index("--id") + 1] = "3"
    assert agent_3["environment"][CREDENTIALS_ENV] == "/matrpo/access/agent_3/agent_3.json"
    data["services"]["agent_3"] = agent_3
    processes, volume_dirs = local_plan(data, tmp_path)
    outcome = compose.run(processes, tmp_path / "logs", timeout_s=RUN_TIMEOUT_S)
    try:
        assert all(outcome.codes[p.name] == 0 for p in processes), outcome.report()
        assert len(agent_services(data)) == 4
        check_short_training(volume_dirs["run"], data)
    finally:
        assert leftovers(str(tmp_path)) == []


def test_unset_variable_without_default_is_an_error():
    with pytest.raises(ComposeError, match="NOPE"):
        compose.interpolate("a ${NOPE} b", {})
    assert compose.interpolate("${A:-x}/${A-y}/$$/${B}", {"A": "", "B": "b"}) == "x//$/b"


def _mutated(edit):
    data = copy.deepcopy(compose.load(variables=SHORT))
    edit(data["services"])
    return data


def _replace(cmd, old, new):
    return [re.sub(old, new, x) for x in cmd]


@pytest.mark.parametrize(
    "edit, match",
    [
        # a client pointed at a port the router does not listen on
        (
            lambda s: s["agent_1"].update(
                command=_replace(s["agent_1"]["command"], "7447", "7448")
            ),
            "agent_1 connects to zenohd:7448",
        ),
        # a wrong service name in an endpoint
        (
            lambda s: s["env_server"].update(
                command=_replace(s["env_server"]["command"], "zenohd", "zenoh")
            ),
            "names no service",
        ),
        # the router published on a port it does not listen on
        (lambda s: s["zenohd"].update(ports=["127.0.0.1:7447:7450"]), "publishes container port"),
        # the run directory outside the volume
        (
            lambda s: s["agent_0"].update(
                command=_replace(s["agent_0"]["command"], "^/matrpo/run$", "/matrpo/runs")
            ),
            "on no volume",
        ),
        # an environment path outside the volumes
        (
            lambda s: s["agent_0"]["environment"].update(MATRPO_CREDENTIALS="/secrets/a.json"),
            "on no volume",
        ),
        # an undeclared volume
        (lambda s: s["agent_2"].update(volumes=["other:/matrpo/run"]), "not declared"),
        # a volume mount of a host path (Compose wants a declared volume there)
        (lambda s: s["agent_2"]["volumes"][1].update(source="/tmp/run"), "volume mount of"),
        # a file of another agent's folder: agent_1 mounts only its own
        (
            lambda s: s["agent_1"]["environment"].update(
                MATRPO_CREDENTIALS="/matrpo/run/agent_0/checkpoint.pt"
            ),
            "on no volume",
        ),
        # a subpath escaping its volume
        (lambda s: s["agent_1"]["volumes"][1]["volume"].update(subpath="../run"), "subpath"),
        # the credentials file on a path the service does not mount
        (
            lambda s: s["agent_1"]["environment"].update(
                MATRPO_CREDENTIALS="/matrpo/access/agent_0/agent_0.json"
            ),
            "on no volume",
        ),
    ],
)
def test_wrong_compose_wiring_is_refused(tmp_path, edit, match):
    with pytest.raises(ComposeError, match=match):
        local_plan(_mutated(edit), tmp_path)


def test_a_subpath_nobody_wrote_fails_at_start(tmp_path):
    """Like Docker, a container whose volume subpath does not exist does not start."""

    def edit(services):
        services["agent_0"]["volumes"][1]["volume"]["subpath"] = "agent_9"

    processes, volume_dirs = local_plan(_mutated(edit), tmp_path)
    agent = next(p for p in processes if p.name == "agent_0")
    # what the config and access steps write for agent_0
    for folder in ("run/public", "access/agent_0"):
        (tmp_path / f"volume-{folder}").mkdir(parents=True)
    with pytest.raises(ComposeError, match="mount sources missing"):
        compose.start(agent, tmp_path / "agent_0.log")
    assert agent.mounts.pop("/matrpo/run/agent_0") == volume_dirs["run"] / "agent_9"
    assert all(h.exists() for h in agent.mounts.values())  # the control: the rest exist


def test_wrong_flag_fails_its_process(tmp_path):
    """A flag the program does not know makes that service exit non-zero (argparse: 2)."""

    def edit(services):
        cmd = services["env_server"]["command"]
        services["env_server"]["command"] = _replace(cmd, "^--run-dir$", "--rundir")
        services["zenohd"]["command"] = _replace(
            services["zenohd"]["command"], "^--listen$", "--listn"
        )

    processes, volume_dirs = local_plan(_mutated(edit), tmp_path)
    keep = [p for p in processes if p.name in ("zenohd", "env_server")]
    # the config and access steps do not run: their (empty) directories let the mounts exist,
    # and both programs stop at their command line before reading any file
    for name in ("router", "env_server"):
        (volume_dirs["access"] / name).mkdir()
    for name in ("public", "env_server"):
        (volume_dirs["run"] / name).mkdir()
    for p in keep:
        p.one_shot = False
        p.daemon = False
    outcome = compose.run(keep, tmp_path / "logs", timeout_s=60, stop_on_failure=False)
    assert outcome.codes["env_server"] == 2, outcome.report()
    assert outcome.codes["zenohd"] == 2, outcome.report()
    assert "required: --run-dir" in outcome.logs["env_server"].read_text()
    assert "unrecognized arguments: --listn" in outcome.logs["zenohd"].read_text()
    assert leftovers(str(tmp_path)) == []


def test_dockerfile_installs_cpu_torch_then_the_lock_then_the_project():
    text = (compose.ROOT / "Dockerfile").read_text()
    steps = [line.split()[0] for line in text.splitlines() if line and line[0].isupper()]
    assert steps[0] == "FROM" and "FROM python:3.11-slim" in text
    assert "ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu" in text
    torch_at = text.index('RUN pip install "${TORCH_SPEC}" ${TORCH_INDEX_URL:+--index-url')
    lock_at = text.index("RUN pip install -r requirements/base.lock")
    assert torch_at < lock_at < text.index("RUN pip install --no-build-isolation --no-deps .")
    for line in text.splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (compose.ROOT / src).exists(), src
    data = compose.load(variables={})
    for name, svc in data["services"].items():
        if "build" in svc:
            assert svc["build"]["dockerfile"] == "Dockerfile", name
            volumes = svc["volumes"]
            sources = [v["source"] if isinstance(v, dict) else v.split(":")[0] for v in volumes]
            assert "run" in sources, name


def test_python_router_takes_its_endpoints_from_the_config_file(tmp_path):
    """Like zenohd: without --listen the router listens where the --config file says; a file
    zenoh cannot parse fails the router (exit 1)."""
    port = free_port()
    good = tmp_path / "router.json5"
    good.write_text(f'{{ // comment\n  listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},\n}}\n')
    bad = tmp_path / "bad.json5"
    bad.write_text("{ listen: { endpoints: [")
    procs: dict[str, subprocess.Popen] = {}
    try:
        for name, path in (("good", good), ("bad", bad)):
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", "bus.router", "-c", str(path)],
                start_new_session=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        assert wait_until(lambda: port_open(port), 20)
        assert procs["bad"].wait(timeout=20) == 1
    finally:
        for proc in procs.values():
            compose.stop(proc)
    assert procs["good"].returncode == 0  # a clean stop on SIGTERM


# ---------------------------------------------------------------- the documented commands

DOCUMENTED_IN = ("docker-compose.yml", "README.md", "docs/deployment.md")
COMPOSE_LINE = re.compile(r"docker compose ([^`#\n]*)")
ABORTING = ("--exit-code-from", "--abort-on-container-exit")


def documented_compose_commands() -> list[tuple[str, list[str]]]:
    """(file, argv after `docker compose`) of every compose command in the docs and the
    compose file's header; options that take a value are kept with it."""
    found = []
    for name in DOCUMENTED_IN:
        path = compose.ROOT / name
        if path.exists():
            for match in COMPOSE_LINE.finditer(path.read_text()):
                found.append((name, match.group(1).split()))
    return found


def one_shot_services(data: dict) -> set[str]:
    """Services that others wait for to *complete*: they exit by design."""
    return {
        dep
        for svc in data["services"].values()
        for dep, condition in compose.dependencies(svc).items()
        if condition == "service_completed_successfully"
    }


def named_services(args: list[str], valued: tuple[str, ...]) -> list[str]:
    """The positional service names of a compose sub-command's arguments."""
    names, skip = [], False
    for arg in args[1:]:
        if skip:
            skip = False
        elif arg.startswith("-"):
            skip = arg in valued and "=" not in arg
        else:
            names.append(arg)
    return names


def compose_command_problems(commands: list[tuple[str, list[str]]], data: dict) -> list[str]:
    """Why a documented command would not train to the end with env_server's exit code."""
    services, one_shot = set(data["services"]), one_shot_services(data)
    problems, waits_for = [], set()
    for where, args in commands:
        if not args:
            continue
        verb = args[0]
        if verb == "up" and any(a.startswith(ABORTING) for a in args):
            names = named_services(args, ("--exit-code-from",))
            if not names:
                problems.append(f"{where}: `up {' '.join(args[1:])}` aborts when a one-shot "
                                "service exits; name the long-lived services")  # fmt: skip
            problems += [f"{where}: `up` names one-shot {n}" for n in names if n in one_shot]
        if verb == "wait":
            names = named_services(args, ("--wait-timeout",))
            problems += [f"{where}: `wait` names unknown {n}" for n in names if n not in services]
            problems += [f"{where}: `wait` names one-shot {n}" for n in names if n in one_shot]
            waits_for.update(names)
    detached = [w for w, a in commands if a and a[0] == "up" and {"-d", "--detach"} & set(a)]
    if detached and "env_server" not in waits_for:
        problems.append(f"{detached[0]}: `up --detach` but no `wait env_server` for the result")
    return problems


def test_documented_compose_commands_cannot_be_torn_down_by_one_shot_services():
    """The commands of README/docs and of docker-compose.yml's header: `up --detach` then
    `wait env_server` (exits with its code), never an aborting `up` that names no services."""
    data = compose.load(variables={})
    commands = documented_compose_commands()
    assert any(a[:1] == ["wait"] for _w, a in commands), commands
    assert one_shot_services(data) == {"config", "access"}
    assert compose_command_problems(commands, data) == []


@pytest.mark.parametrize(
    ("line", "problem"),
    [
        ("up --build --exit-code-from env_server", "aborts when a one-shot"),
        ("up --abort-on-container-exit config env_server", "names one-shot config"),
        ("wait config", "names one-shot config"),
        ("wait env_servr", "names unknown env_servr"),
    ],
)
def test_a_compose_command_that_can_be_torn_down_is_refused(line, problem):
    data = compose.load(variables={})
    problems = compose_command_problems([("doc", line.split())], data)
    assert any(problem in p for p in problems), problems
    detached = compose_command_problems([("doc", ["up", "--detach"])], data)
    assert any("no `wait env_server`" in p for p in detached), detached
