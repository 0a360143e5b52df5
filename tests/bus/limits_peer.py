"""Test helper process for tests/bus/test_limits.py: a peer that misbehaves, or one that
receives and reports what it got and what it cost.

Usage::

    python limits_peer.py raw-router --listen E          # zenoh's defaults: no cap, SHM on
    python limits_peer.py flood --connect E --key K --size BYTES [--n N] [--marker KEY]
    python limits_peer.py receive --connect E --sub EXPR --token KEY --marker KEY
    python limits_peer.py login --connect E              # credentials from $MATRPO_CREDENTIALS

``flood`` is an attacker's raw zenoh client (no cap, shared memory on with a 128 MiB pool,
not ``bus.config``): it waits (at most 20 s) for the liveliness token ``--wait-token`` if
given, puts N payloads of BYTES bytes on K, then one small message on ``--marker``, prints
``done`` and sleeps until killed (at most 60 s). ``receive`` is a
``bus.Bus`` client: it subscribes to EXPR, declares KEY, prints ``ready``, and once the marker
arrives (or after 20 s) prints one JSON line ``{"got": [[key, size], ...], "hwm_kb_before",
"hwm_kb_after"}`` (peak resident memory from /proc/self/status). ``login`` opens a session
with its credentials, puts one message and prints ``opened``.
"""

import argparse
import json
import sys
import time

import zenoh

from bus import Bus
from bus.access import credentials_from_env


def say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def hwm_kb() -> int:
    """Peak resident set size of this process (VmHWM) in kB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM in /proc/self/status")


def raw_router(args: argparse.Namespace) -> int:
    cfg = {"mode": "router", "listen": {"endpoints": [args.listen]},
           "scouting": {"multicast": {"enabled": False}}}  # fmt: skip
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    say("ready")
    time.sleep(60)
    session.close()
    return 0


def flood(args: argparse.Namespace) -> int:
    shm = {"enabled": True, "transport_optimization": {"enabled": True, "pool_size": 1 << 27}}
    cfg = {"mode": "client", "connect": {"endpoints": [args.connect]},
           "scouting": {"multicast": {"enabled": False}},
           "transport": {"shared_memory": shm}}  # fmt: skip
    try:
        config = zenoh.Config.from_json5(json.dumps(cfg))
    except zenoh.ZError:  # an older zenoh (< 1.x with shm optimisation): its defaults then
        del shm["transport_optimization"]
        config = zenoh.Config.from_json5(json.dumps(cfg))
    session = zenoh.open(config)
    if args.wait_token:
        deadline = time.monotonic() + 20
        while not [r for r in session.liveliness().get(args.wait_token, timeout=1) if r.ok]:
            if time.monotonic() > deadline:
                return 2
            time.sleep(0.1)
    block = zenoh.CongestionControl.BLOCK
    payload = bytes(args.size)
    for _ in range(args.n):
        session.put(args.key, payload, congestion_control=block)
    if args.marker:
        session.put(args.marker, b"marker", congestion_control=block)
    say("done")
    time.sleep(60)
    session.close()
    return 0


def receive(args: argparse.Namespace) -> int:
    with Bus.client(args.connect, name="receiver") as bus:
        bus.subscribe(args.sub)
        bus.declare_token(args.token)
        before = hwm_kb()
        say("ready")
        got = []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            item = bus.recv(args.sub, timeout=0.5)
            if item is None:
                continue
            got.append([item[0], len(item[1])])
            if item[0] == args.marker:
                break
        report = {"got": got, "hwm_kb_before": before, "hwm_kb_after": hwm_kb()}
        say(json.dumps(report))
    return 0


def login(args: argparse.Namespace) -> int:
    with Bus.client(args.connect, name="login", **credentials_from_env()) as bus:
        bus.put("limits/login", b"hello")
        say("opened")
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["raw-router", "flood", "receive", "login"])
    p.add_argument("--listen")
    p.add_argument("--connect")
    p.add_argument("--key")
    p.add_argument("--size", type=int, default=0)
    p.add_argument("--n", type=int, default=1)
    p.add_argument("--marker")
    p.add_argument("--wait-token")
    p.add_argument("--sub")
    p.add_argument("--token")
    args = p.parse_args()
    role = {"raw-router": raw_router, "flood": flood, "receive": receive, "login": login}
    return role[args.role](args)


if __name__ == "__main__":
    sys.exit(main())
