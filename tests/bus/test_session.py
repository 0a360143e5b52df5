"""The Bus over a real router process on 127.0.0.1: delivery, bursts, liveliness, shutdown."""

import logging
import queue
import signal
import statistics
import time

import msgpack
import numpy as np
import pytest
import zenoh
from bus_factories import all_samples, make_link
from bus_procs import HERE, kill, router_process, spawn, start_router

from bus import (
    ActionMsg,
    Bus,
    CtlMsg,
    DropCounter,
    KxMsg,
    LinkMsg,
    ObsMsg,
    ScaleMsg,
    action_key,
    alive_key,
    all_alive_keys,
    all_keys,
    ctl_key,
    decode,
    encode,
    kx_key,
    link_key,
    obs_key,
    scale_key,
)
from tests.procs import free_port, port_open, wait_until

log = logging.getLogger("test.bus")
RUN = "t1"
HOLDER = str(HERE / "token_holder.py")


@pytest.fixture(scope="module")
def router():
    with router_process() as (proc, endpoint):
        yield endpoint
        assert proc.poll() is None, "router died during the tests"


@pytest.fixture
def pair(router):
    with Bus.client(router, name="a") as a, Bus.client(router, name="b") as b:
        yield a, b


def _ready(rx: Bus, sub: str, token: str, tx: Bus) -> None:
    """Receiver subscribes then declares a token; the sender waits for the token (a put before
    the subscriber is declared is lost: bus/session.py)."""
    rx.subscribe(sub)
    rx.declare_token(token)
    assert tx.wait_for_tokens([token], timeout=5)


def _key_of(msg) -> str:
    if isinstance(msg, ObsMsg):
        return obs_key(RUN, 0)
    if isinstance(msg, ActionMsg):
        return action_key(RUN, msg.sender)
    if isinstance(msg, LinkMsg):
        return link_key(RUN, *msg.edge, msg.sender)
    if isinstance(msg, ScaleMsg):
        return scale_key(RUN, msg.sender)
    if isinstance(msg, KxMsg):
        return kx_key(RUN, msg.sender)
    return ctl_key(RUN, "start")


def _type_of(key: str) -> type:
    part = key.split("/")[2]
    kinds = {"env": ObsMsg, "agent": ActionMsg, "link": LinkMsg, "kx": KxMsg, "scale": ScaleMsg}
    return kinds.get(part, CtlMsg)


def test_roundtrip_of_every_message_type(pair):
    a, b = pair
    _ready(a, all_keys(RUN), alive_key(RUN, "test", "a"), b)
    sent = all_samples()
    for msg in sent:
        b.put(_key_of(msg), encode(msg))
    got = []
    for _ in sent:
        item = a.recv(all_keys(RUN), timeout=5)
        assert item is not None, f"only {len(got)} of {len(sent)} arrived"
        key, payload = item
        got.append((key, decode(payload, _type_of(key))))
    assert [k for k, _ in got] == [_key_of(m) for m in sent]
    assert [m for _, m in got] == sent
    assert a.recv(all_keys(RUN), timeout=0.1) is None


def test_subscription_is_selective(pair):
    a, b = pair
    _ready(a, obs_key(RUN, 1), alive_key(RUN, "test", "sel"), b)
    b.put(obs_key(RUN, 0), b"for agent 0")
    b.put(obs_key(RUN, 2), b"for agent 2")
    b.put(obs_key(RUN, 1), b"for agent 1")
    assert a.recv(obs_key(RUN, 1), timeout=5) == (obs_key(RUN, 1), b"for agent 1")
    assert a.recv(obs_key(RUN, 1), timeout=0.2) is None


def test_100_round_trips_of_10kb_through_the_router(pair):
    """Every ping is answered (the round-trip time is logged; its figures belong to
    docs/performance.md's benchmarks, not to a test's pass or fail)."""
    a, b = pair
    _ready(b, "rtt/ping", "rtt/alive/b", a)
    _ready(a, "rtt/pong", "rtt/alive/a", b)
    payload = bytes(10_000)
    times = []
    for _ in range(100):
        t0 = time.perf_counter()
        a.put("rtt/ping", payload)
        assert b.recv("rtt/ping", timeout=5) == ("rtt/ping", payload)
        b.put("rtt/pong", payload)
        assert a.recv("rtt/pong", timeout=5) == ("rtt/pong", payload)
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    log.info(
        "10 KB round trip via router: median %.0f us, max %.0f us", median * 1e6, 1e6 * max(times)
    )


def test_burst_of_1000_40kb_messages_from_another_process_is_lossless(router):
    n, size = 1000, 40_000
    key = "burst/data"
    rx_token = "burst/alive/rx"
    with Bus.client(router, name="rx") as rx:
        rx.subscribe(key)
        rx.declare_token(rx_token)
        proc = spawn(
            HOLDER, "--connect", router, "--token", "burst/alive/tx",
            "--wait-token", rx_token, "--put", key, "--n", str(n), "--size", str(size),
        )  # fmt: skip
        try:
            got = []
            deadline = time.monotonic() + 30
            while len(got) < n and time.monotonic() < deadline:
                item = rx.recv(key, timeout=1)
                if item is None:
                    assert proc.poll() is None, proc.communicate(timeout=5)
                    continue
                got.append(item[1])
            assert len(got) == n
            assert all(len(p) == size for p in got)
            assert [int.from_bytes(p[:4], "little") for p in got] == list(range(n))
        finally:
            kill(proc)


def test_liveliness_tokens_seen_and_loss_noticed_on_kill(router):
    token = alive_key(RUN, "agent", 7)
    events: queue.Queue = queue.Queue()
    with Bus.client(router, name="watcher") as bus:
        bus.watch_tokens(all_alive_keys(RUN), lambda k, alive: events.put((k, alive)))
        assert not bus.wait_for_tokens([token], timeout=0.3)
        proc = spawn(HOLDER, "--connect", router, "--token", token)
        try:
            assert bus.wait_for_tokens([token], timeout=10)
            assert events.get(timeout=5) == (token, True)
            with Bus.client(router, name="snapshot") as snap:  # get-based, no subscriber
                assert token in snap.alive(all_alive_keys(RUN))
            t0 = time.monotonic()
            proc.kill()
            proc.wait(timeout=5)
            assert events.get(timeout=10) == (token, False)
            log.info("token loss noticed %.3f s after SIGKILL", time.monotonic() - t0)
            assert events.empty()
            with Bus.client(router, name="snapshot") as snap:
                assert token not in snap.alive(all_alive_keys(RUN))
        finally:
            kill(proc)


def test_wait_for_tokens_rejects_wildcards(pair):
    with pytest.raises(ValueError, match="exact"):
        pair[0].wait_for_tokens([all_alive_keys(RUN)], timeout=0.1)


def test_token_withdrawn_on_undeclare_and_history(pair):
    a, b = pair
    token = alive_key(RUN, "env", "server")
    a.declare_token(token)
    assert b.wait_for_tokens([token], timeout=5)
    seen: queue.Queue = queue.Queue()
    b.watch_tokens(token, lambda k, alive: seen.put((k, alive)), history=True)
    assert seen.get(timeout=5) == (token, True)  # already present: reported from history
    a.undeclare_token(token)
    assert seen.get(timeout=5) == (token, False)


def test_malformed_messages_over_the_bus_are_counted_drops(pair):
    a, b = pair
    key = link_key(RUN, 0, 1, 1)
    _ready(a, key, alive_key(RUN, "agent", 0), b)
    good = make_link(sender=1)
    nan = make_link(sender=1).to_dict()
    nan["r"]["data"] = np.full((3, 10), np.nan, dtype="<f4").tobytes()
    bad_version = dict(good.to_dict(), v=99)
    payloads = [
        b"\x00garbage\xff",
        msgpack.packb(bad_version),
        msgpack.packb(nan),
        encode(make_link(sender=0)),  # unknown sender on this key
        encode(good),
    ]
    for p in payloads:
        b.put(key, p)
    drops = DropCounter("agent-0")
    out = []
    for _ in payloads:
        item = a.recv(key, timeout=5)
        assert item is not None
        msg = drops.decode(item[1], LinkMsg, key=item[0], senders={1}, shape={"r": (3, 10)})
        if msg is not None:
            out.append(msg)
    assert out == [good]
    assert drops.counts == {"garbage": 1, "version": 1, "non_finite": 1, "sender": 1}


def test_bus_misuse_errors(router):
    bus = Bus.client(router, name="misuse")
    with pytest.raises(RuntimeError, match="not open"):
        bus.put("x", b"")
    with bus:
        with pytest.raises(KeyError):
            bus.recv("never/subscribed", timeout=0)
        with pytest.raises(RuntimeError, match="already open"):
            bus.open()
    assert not bus.is_open
    bus.close()  # idempotent


def test_open_fails_fast_without_router_and_retries_bounded():
    dead = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(zenoh.ZError):
        Bus.client(dead).open()
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        Bus.client(dead).open(retry_s=0.5)
    assert 0.4 < time.monotonic() - t0 < 5


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_router_stops_on_signal_and_leaves_nothing_behind(sig):
    port = free_port()
    proc = start_router(port)
    try:
        with Bus.client(f"tcp/127.0.0.1:{port}", name="c") as bus:
            bus.subscribe("x/**")
            bus.declare_token("x/alive")
            t0 = time.monotonic()
            proc.send_signal(sig)
            rc = proc.wait(timeout=5)
            elapsed = time.monotonic() - t0
        assert rc == 0
        assert elapsed < 5
        _, err = proc.communicate(timeout=5)
        assert f"listening on tcp/127.0.0.1:{port}" in err
        assert wait_until(lambda: not port_open(port), 5)
    finally:
        kill(proc)


def test_second_router_on_a_busy_port_exits_nonzero():
    port = free_port()
    first = start_router(port)
    second = spawn("-m", "bus.router", "--listen", f"tcp/127.0.0.1:{port}")
    try:
        assert second.wait(timeout=10) != 0
        assert first.poll() is None
    finally:
        kill(second)
        kill(first)


_EXIT_SCRIPT = """
import os, sys
from bus import Bus
bus = Bus.client(sys.argv[1], name="exit").open()
bus.subscribe("x/**")
bus.watch_tokens("x/alive/**", lambda k, a: None)
bus.declare_token("x/alive/me")
if sys.argv[2] == "fork":
    pid = os.fork()
    if pid == 0:
        try:
            bus.put("x/y", b"from a forked child")
        except RuntimeError as exc:
            os._exit(0 if "fork" in str(exc) else 3)
        os._exit(4)
    _, status = os.waitpid(pid, 0)
    bus.close()
    sys.exit(os.waitstatus_to_exitcode(status))
bus.close()
"""


@pytest.mark.parametrize("mode", ["close", "fork"])
def test_process_with_callback_subscribers_exits_after_close(router, mode):
    """A closed Bus lets the interpreter exit; a forked child cannot use the parent's session."""
    proc = spawn("-c", _EXIT_SCRIPT, router, mode)
    try:
        rc = proc.wait(timeout=15)
        assert rc == 0, proc.communicate(timeout=5)
    finally:
        kill(proc)


def test_run_router_in_a_thread_routes_and_stops():
    import threading

    from bus.router import run_router

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    stop, ready = threading.Event(), threading.Event()
    worker = threading.Thread(target=run_router, args=(endpoint, stop), kwargs={"ready": ready})
    worker.start()
    try:
        assert ready.wait(10)
        with Bus.client(endpoint, name="a") as a, Bus.client(endpoint, name="b") as b:
            _ready(a, "th/x", "th/alive/a", b)
            b.put("th/x", b"via thread router")
            assert a.recv("th/x", timeout=5) == ("th/x", b"via thread router")
    finally:
        stop.set()
        worker.join(timeout=10)
    assert not worker.is_alive()
    assert wait_until(lambda: not port_open(port), 5)
