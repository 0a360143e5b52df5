"""Many hosts, on one machine: the router, the env server and each agent in its own network
namespace, joined by veth links to a bridge in the router's namespace (subnet 10.213.77.0/24,
which exists only inside those namespaces). Each process is docker-compose.yml's command for its
service, run with ``ip netns exec NS``; clients connect to the router's veth address, with the
credentials and the router config (authentication + access policy) of the compose file's
``access`` step. The short training (two iterations) must complete.

Run on demand, as root: ``.venv/bin/python -m pytest -m slow tests/deploy/test_netns.py``.
Skipped unless root and ``ip netns`` works. Everything it creates (namespaces, their bridge and
veth pairs, processes) is removed in ``finally``; the host's own interfaces are never touched
(both ends of every veth pair are created directly inside the test's namespaces).

Twice: over plain TCP as docker-compose.yml is, and over TLS with the compose file switched as
docs/deployment.md says (``compose.with_tls``: ``matrpo-access --tls --tls-host zenohd``, here
also ``--tls-host 10.213.77.1``, the address the clients dial, and ``tls/`` endpoints); then the
router's certificate must verify against the run's CA for every client, across namespaces.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest

from bus.access import load_credentials
from tests.procs import leftovers

from . import compose
from .compose import SHORT, agent_services, check_short_training

pytestmark = pytest.mark.slow

SUBNET = "10.213.77"
ROUTER_ADDRESS = f"{SUBNET}.1"
RUN_TIMEOUT_S = 300.0


def zenoh_json(path: Path, key: str) -> str:
    """``key`` of the zenoh config file ``path``, as zenoh's own parser reads it."""
    import zenoh  # only bus/ imports zenoh in the project; tests may

    return zenoh.Config.from_file(str(path)).get_json(key)


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, timeout=20, capture_output=True)


def netns_list() -> str:
    return subprocess.run(
        ["ip", "netns", "list"], check=True, timeout=20, capture_output=True, text=True
    ).stdout


@pytest.fixture
def namespaces():
    """{service: namespace} for the router, the env server and every agent, wired to a
    bridge in the router's namespace; removed afterwards."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2")
    prefix = f"mtrpo-{uuid.uuid4().hex[:6]}-"
    data = compose.load(variables=SHORT)
    nodes = ["env_server", *sorted(agent_services(data))]
    names = {"zenohd": prefix + "router"} | {n: prefix + n for n in nodes}
    created: list[str] = []
    try:
        try:
            ip("netns", "add", names["zenohd"])
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"ip netns does not work here: {exc.stderr!r}")
        created.append(names["zenohd"])
        hub = names["zenohd"]
        ip("-n", hub, "link", "set", "lo", "up")
        ip("-n", hub, "link", "add", "br0", "type", "bridge")
        ip("-n", hub, "addr", "add", f"{ROUTER_ADDRESS}/24", "dev", "br0")
        ip("-n", hub, "link", "set", "br0", "up")
        for i, node in enumerate(nodes):
            ns = names[node]
            ip("netns", "add", ns)
            created.append(ns)
            # both ends born inside the test's namespaces: v<i> in the hub, eth0 in the node
            ip("-n", hub, "link", "add", f"v{i}", "type", "veth", "peer", "name", "eth0",
               "netns", ns)  # fmt: skip
            ip("-n", hub, "link", "set", f"v{i}", "master", "br0", "up")
            ip("-n", ns, "addr", "add", f"{SUBNET}.{10 + i}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield names
    finally:
        for ns in reversed(created):
            subprocess.run(["ip", "netns", "del", ns], timeout=20, capture_output=True)
        assert prefix not in netns_list()


@pytest.mark.parametrize("proto", ["tcp", "tls"])
def test_router_env_server_and_agents_in_separate_namespaces_train(tmp_path, namespaces, proto):
    data = compose.load(variables=SHORT)
    if proto == "tls":
        data = compose.with_tls(data, extra_hosts=(ROUTER_ADDRESS,))
    nodes = ["env_server", *sorted(agent_services(data))]
    address = {"zenohd": ROUTER_ADDRESS} | {n: f"{SUBNET}.{10 + i}" for i, n in enumerate(nodes)}
    volume_dirs = {name: tmp_path / f"volume-{name}" for name in data["volumes"]}
    for d in volume_dirs.values():
        d.mkdir()
    run_dir = volume_dirs["run"]
    processes = compose.plan(
        data,
        host_of=lambda name: address.get(name, "127.0.0.1"),
        port_of=lambda _name, port: port,  # every namespace has its own ports
        volume_dirs=volume_dirs,
        image_dir=tmp_path / "images",
    )
    for p in processes:
        if p.name in nodes or p.name == "zenohd":
            assert f"{proto}/{ROUTER_ADDRESS}:7447" in p.argv, p.argv
            assert not any(a.startswith("tcp/" if proto == "tls" else "tls/") for a in p.argv)

    def prefix(p: compose.Process) -> list[str]:
        # the config and access steps only write files: they run on the host
        return ["ip", "netns", "exec", namespaces[p.name]] if p.name in namespaces else []

    outcome = compose.run(processes, tmp_path / "logs", timeout_s=RUN_TIMEOUT_S, prefix=prefix)
    try:
        assert all(outcome.codes[p.name] == 0 for p in processes), outcome.report()
        check_short_training(run_dir, data)
        # with authentication and the access policy on, as in docker-compose.yml
        router_log = outcome.logs["zenohd"].read_text()
        assert "access control on (default deny" in router_log, router_log
        assert "authentication on" in router_log, router_log
        access = volume_dirs["access"]
        if proto == "tls":
            # the router served TLS with the generated key; every client held only the CA
            conf = access / "router" / "zenohd.json5"
            tls = json.loads(zenoh_json(conf, "transport/link/tls"))
            assert tls["listen_certificate"].startswith(str(access / "router")), tls
            for node in nodes:
                creds = load_credentials(access / node / f"{node}.json")
                assert creds["root_ca"] == str((access / node / "ca.pem").resolve())
                assert sorted(x.name for x in (access / node).iterdir()) == sorted(
                    [f"{node}.json", "ca.pem"]
                )
        else:
            assert not any(access.rglob("*.pem"))
    finally:
        assert leftovers(str(tmp_path)) == []
