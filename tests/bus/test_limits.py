"""Limits on what a peer can send (docs/security.md): the message-size cap of routers and
clients, bounded subscriber queues, rate-limited drop warnings, and zenoh's own log never
printing credentials. Real processes on 127.0.0.1; every wait is bounded."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from bus_procs import HERE, SRC, kill, router_process, spawn, start_router

from bus import Bus, DropCounter, LinkMsg, client_config, encode, router_config
from bus.access import (
    CREDENTIALS_ENV,
    access_sections,
    credentials_file,
    new_credentials,
    users,
    write_credentials,
)
from bus.config import (
    MAX_MESSAGE_BYTES,
    ZENOH_MAX_MESSAGE_SIZE,
    safe_rust_log,
    transport_limits,
)
from bus.schemas import MAX_LOGGED_KEYS, DecodeError
from bus.session import MAX_QUEUED_BYTES, MAX_QUEUED_SAMPLES
from tests.procs import free_port, port_open, wait_until
from topology import ring

PEER = str(HERE / "limits_peer.py")
HOLDER = str(HERE / "token_holder.py")
BIG = 50_000_000  # the audit's 50 MB put
GROWTH_KB = 25 * 1024  # measured: capped < 1 MB; uncapped router +65 MB, client +95 MB


def _get(cfg, key):
    return json.loads(cfg.get_json(key))


def _hwm_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError(f"no VmHWM for {pid}")


def _flood(endpoint: str, size: int):
    """The attacker: puts ``size`` bytes on lim/big twice (measured: zenoh's first put of a
    session may not yet go by shared memory, a later one does), then lim/marker, once
    lim/alive/rx is up."""
    return spawn(PEER, "flood", "--connect", endpoint, "--key", "lim/big", "--size", str(size),
                 "--n", "2", "--marker", "lim/marker", "--wait-token", "lim/alive/rx")  # fmt: skip


def _until_marker(bus: Bus, sub: str, marker: str, timeout: float = 20.0) -> list:
    got = []
    for key, payload in bus.messages(
        sub, timeout, check=lambda: None, timed_out=lambda: AssertionError(got), poll_s=0.5
    ):
        got.append((key, len(payload)))
        if key == marker:
            return got
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------- the size cap


def test_cap_fits_the_largest_legitimate_message_with_headroom():
    paper = LinkMsg(iteration=10**6, activation=999, sender=11, edge=(10, 11),
                    r=np.zeros((12, 10_000), np.float32))  # fmt: skip
    assert 8 * len(encode(paper)) <= MAX_MESSAGE_BYTES < ZENOH_MAX_MESSAGE_SIZE
    assert BIG > ZENOH_MAX_MESSAGE_SIZE


def test_every_config_carries_the_cap_and_no_shared_memory(tmp_path):
    auth = {"transport": {"auth": {"usrpwd": {"dictionary_file": str(tmp_path / "p.txt")}}}}
    (tmp_path / "p.txt").write_text("u:p\n")
    zenohd = tmp_path / "zenohd.json5"
    zenohd.write_text('{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:1"]}, '
                      'transport: {link: {rx: {max_message_size: 1073741824}}}}')  # fmt: skip
    configs = [
        client_config("tcp/127.0.0.1:1"),
        client_config("tcp/127.0.0.1:1", user="u", password="p"),
        router_config("tcp/127.0.0.1:1"),
        router_config("tcp/127.0.0.1:1", extra=auth),
        router_config(None, file=zenohd),
    ]
    for cfg in configs:
        assert _get(cfg, "transport/link/rx/max_message_size") == ZENOH_MAX_MESSAGE_SIZE
        assert _get(cfg, "transport/shared_memory/enabled") is False
    # merging the cap keeps the other transport settings
    assert _get(configs[1], "transport/auth/usrpwd/user") == "u"
    assert _get(configs[3], "transport/auth/usrpwd/dictionary_file") == str(tmp_path / "p.txt")
    assert transport_limits()["link"]["rx"]["max_message_size"] == ZENOH_MAX_MESSAGE_SIZE
    with pytest.raises(ValueError):
        transport_limits(1000)


def test_put_refuses_a_payload_above_the_cap(tmp_path):
    bus = Bus.client(f"tcp/127.0.0.1:{free_port()}", name="big")  # never opened: checked first
    with pytest.raises(ValueError, match="MAX_MESSAGE_BYTES"):
        bus.put("x", bytes(MAX_MESSAGE_BYTES + 1))


@pytest.fixture
def fresh_router():
    """A bus.router process of its own (its memory is measured)."""
    with router_process() as router:
        yield router


@pytest.mark.parametrize("size", [MAX_MESSAGE_BYTES, BIG], ids=["4MiB-passes", "50MB-dropped"])
def test_router_drops_an_oversized_put_without_growing(fresh_router, size):
    """An attacker's raw client (no cap, shared memory on) puts `size` bytes then a marker:
    the router (bus.router) forwards the legitimate maximum and drops the 50 MB put after
    buffering at most the cap; the attacker's link stays up (its marker arrives)."""
    router, endpoint = fresh_router
    with Bus.client(endpoint, name="rx") as rx:
        rx.subscribe("lim/**")
        rx.declare_token("lim/alive/rx")
        before = _hwm_kb(router.pid)
        flood = _flood(endpoint, size)
        try:
            got = _until_marker(rx, "lim/**", "lim/marker")
        finally:
            kill(flood)
        growth = _hwm_kb(router.pid) - before
    if size <= MAX_MESSAGE_BYTES:
        assert got == [("lim/big", size), ("lim/big", size), ("lim/marker", 6)]
    else:
        assert got == [("lim/marker", 6)]
        assert growth < GROWTH_KB, f"router peak grew by {growth} kB"


def test_client_drops_an_oversized_message_behind_a_router_without_cap():
    """Behind a router with zenoh's defaults (no cap, e.g. an external zenohd), a bus client
    drops the 50 MB message itself, and its memory does not grow by it."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn(PEER, "raw-router", "--listen", endpoint)
    receiver = flood = None
    try:
        assert wait_until(lambda: port_open(port) or router.poll() is not None, 10)
        assert router.poll() is None
        receiver = spawn(PEER, "receive", "--connect", endpoint, "--sub", "lim/**",
                         "--token", "lim/alive/rx", "--marker", "lim/marker")  # fmt: skip
        flood = _flood(endpoint, BIG)
        out, err = receiver.communicate(timeout=40)
        assert receiver.returncode == 0, err
        report = json.loads(out.splitlines()[-1])
    finally:
        for proc in (flood, receiver, router):
            if proc is not None:
                kill(proc)
    assert report["got"] == [["lim/marker", 6]]
    growth = report["hwm_kb_after"] - report["hwm_kb_before"]
    assert growth < GROWTH_KB, f"receiver peak grew by {growth} kB"


# ---------------------------------------------------------------------- bounded queues


def test_queue_bounds_fit_a_legitimate_burst():
    # the env server's N * C actions of one step (N = 12, C = B = 100), and 16 messages of
    # the largest size; test_session's burst of 1000 x 40 kB passes with the defaults
    assert MAX_QUEUED_SAMPLES >= 3 * 12 * 100
    assert MAX_QUEUED_BYTES >= 16 * MAX_MESSAGE_BYTES


@pytest.mark.parametrize(
    "bound", [{"max_queued": 100}, {"max_queued_bytes": 100 * 1000}], ids=["samples", "bytes"]
)
def test_full_subscriber_queue_drops_and_counts_with_the_key(router_endpoint, bound, caplog):
    n, key = 1000, "q/data"
    bus = Bus(client_config(router_endpoint), name="rx", **bound)
    with caplog.at_level(logging.WARNING, logger="bus"), bus:
        bus.subscribe(key)
        bus.declare_token("q/alive/rx")
        proc = spawn(HOLDER, "--connect", router_endpoint, "--token", "q/alive/tx", "--wait-token",
                     "q/alive/rx", "--put", key, "--n", str(n), "--size", "1000")  # fmt: skip
        try:
            # nothing is read while the 1000 arrive: 100 are kept, 900 dropped, none blocks
            assert wait_until(lambda: bus.pending(key) + bus.drops.total >= n, 20), (
                bus.pending(key), bus.drops.counts)  # fmt: skip
        finally:
            kill(proc)
        assert bus.pending(key) == 100
        assert bus.drops.counts == {"overflow": n - 100}
        assert bus.drops.by_key == {("overflow", key): n - 100}
        kept = [bus.recv(key, timeout=0) for _ in range(100)]
        assert [int.from_bytes(p[:4], "little") for _, p in kept] == list(range(100))
        # drained: the subscription takes messages again
        bus.put(key, b"\x00" * 1000)
        assert bus.recv(key, timeout=5) is not None
    lines = [r.getMessage() for r in caplog.records if r.name == "bus" and "overflow" in
             r.getMessage()]  # fmt: skip
    assert len(lines) <= 3, lines  # the first drop, then summaries (one at close)
    assert "dropped message on 'q/data'" in lines[0]
    summarised = sum(int(m.group(1)) for m in (re.search(r"(\d+) more drops", x) for x in lines)
                     if m)  # fmt: skip
    assert 1 + summarised == n - 100


@pytest.fixture(scope="module")
def router_endpoint():
    port = free_port()
    proc = start_router(port)
    try:
        yield f"tcp/127.0.0.1:{port}"
    finally:
        kill(proc)


# ---------------------------------------------------------------------- rate-limited warnings


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_drop_warnings_are_rate_limited_and_counts_exact(caplog):
    clock = _Clock()
    drops = DropCounter("env_server", interval_s=10.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="bus"):
        for i in range(1000):
            drops.drop(DecodeError("garbage", f"#{i}"), "k/a")
        drops.drop(DecodeError("stale", "late"), "k/a")  # another reason: its own first line
        drops.drop(DecodeError("garbage", "other key"), "k/b")
        clock.t += 10.0
        drops.drop(DecodeError("garbage", "#1000"), "k/a")  # the interval passed: a summary
        clock.t += 1.0
        drops.drop(DecodeError("garbage", "#1001"), "k/a")
        drops.flush()
        drops.flush()  # nothing left to report
    lines = [r.getMessage() for r in caplog.records if r.name == "bus"]
    assert all(r.levelno == logging.WARNING for r in caplog.records if r.name == "bus")
    assert lines == [
        "env_server: dropped message on 'k/a': garbage: #0",
        "env_server: dropped message on 'k/a': stale: late",
        "env_server: dropped message on 'k/b': garbage: other key",
        "env_server: 1000 more drops of reason 'garbage' on key 'k/a' in the last 10 s "
        "(latest: garbage: #1000)",
        "env_server: 1 more drops of reason 'garbage' on key 'k/a' in the last 1 s "
        "(latest: garbage: #1001)",
    ]
    assert drops.counts == {"garbage": 1003, "stale": 1}
    assert drops.total == 1004
    assert drops.by_key == {("garbage", "k/a"): 1002, ("stale", "k/a"): 1, ("garbage", "k/b"): 1}


def test_made_up_keys_cannot_grow_the_log_or_the_counter(caplog):
    drops = DropCounter("env_server", clock=_Clock())
    with caplog.at_level(logging.WARNING, logger="bus"):
        for i in range(MAX_LOGGED_KEYS + 500):
            drops.drop(DecodeError("sender", "x"), f"agent/{i}/action")
    assert drops.total == MAX_LOGGED_KEYS + 500
    assert len(drops.by_key) == MAX_LOGGED_KEYS + 1
    assert drops.by_key[("sender", "*")] == 500
    assert len([r for r in caplog.records if r.name == "bus"]) == MAX_LOGGED_KEYS + 1


# ---------------------------------------------------------------------- zenoh's own log


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        (None, None),
        ("", None),
        ("debug", "debug,zenoh::api::session=info,zenoh_config=info"),
        ("zenoh=trace", "zenoh=trace,zenoh::api::session=info,zenoh_config=info"),
        ("zenoh::api::session=trace,warn", "warn,zenoh::api::session=info,zenoh_config=warn"),
        ("zenoh::api::session", "zenoh::api::session=info,zenoh_config=info"),
        ("error", "error,zenoh::api::session=error,zenoh_config=error"),
        ("info,zenoh::api::session=off", "info,zenoh::api::session=off,zenoh_config=info"),
        ("[session{x}]=trace,debug", "debug,zenoh::api::session=info,zenoh_config=info"),
    ],
)
def test_safe_rust_log_holds_the_config_targets_at_info(spec, expected):
    assert safe_rust_log(spec) == expected


@pytest.fixture(scope="module")
def auth_router(tmp_path_factory):
    """An authenticating bus.router process run with RUST_LOG=trace, its output in a file."""
    directory = tmp_path_factory.mktemp("limits-auth")
    creds = new_credentials(users(3, "matrpo"))
    passwords = write_credentials(directory, creds)
    access = directory / "access.json5"
    access.write_text(json.dumps(access_sections("lim", ring(3), "matrpo", passwords)))
    port = free_port()
    log_path = directory / "router.out"
    env = dict(os.environ, PYTHONPATH=str(SRC), RUST_LOG="trace")
    with open(log_path, "w") as out:  # a file, not a pipe: trace output would fill a pipe
        proc = subprocess.Popen(
            [sys.executable, "-m", "bus.router", "--listen", f"tcp/127.0.0.1:{port}",
             "--access", str(access)],
            env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        assert wait_until(lambda: port_open(port) or proc.poll() is not None, 10)
        assert proc.poll() is None, log_path.read_text()[-2000:]
        yield f"tcp/127.0.0.1:{port}", creds, directory, log_path
    finally:
        kill(proc)


@pytest.mark.parametrize("rust_log", ["debug", "trace", "zenoh::api::session=trace,debug"])
def test_rust_log_cannot_make_a_client_print_its_password(auth_router, rust_log):
    endpoint, creds, directory, router_log = auth_router
    env = dict(os.environ, PYTHONPATH=str(SRC), RUST_LOG=rust_log)
    env[CREDENTIALS_ENV] = str(credentials_file(directory, "agent_0"))
    done = subprocess.run(
        [sys.executable, PEER, "login", "--connect", endpoint],
        env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    output = done.stdout + done.stderr
    assert done.returncode == 0 and "opened" in done.stdout, output[-3000:]
    assert "DEBUG" in output and "zenoh::net::runtime" in output  # zenoh's log was on
    router_output = router_log.read_text()
    # (names, not the passwords: pytest would print them in a failed comparison)
    assert [user for user, pw in creds.items() if pw in output] == []
    assert [user for user, pw in creds.items() if pw in router_output] == []
