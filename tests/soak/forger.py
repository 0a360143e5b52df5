"""The soak test's injector: a separate OS process that attacks a running, authenticated run.

Run as ``python -m tests.soak.forger --endpoint E --run-dir D --out STATS.json`` (the soak test
starts one per launcher run). It

1. waits until agent_1's credentials in ``<run-dir>/credentials/`` open a session, then checks
   that an outsider is refused at open: no credentials, agent_1 with a wrong password, an
   unknown user with agent_1's password;
2. with agent_1's *valid* credentials, every ``--period`` seconds until SIGTERM (bounded by
   ``--max-s`` and ``--max-rounds``):
   - on keys agent_1 may put (its link keys, its public key and masked share of the secure sum,
     its action, ``ctl/error``):
     only malformed or out-of-place payloads (``forged_messages`` of the integration tests:
     garbage, wrong version, NaN, wrong dtype/shape/sender, an iteration or activation the run
     never reaches). The receivers must drop and count them; none can change the result;
   - on keys it may not put (other agents' actions and link keys, observations, the others'
     public keys and shares, ``ctl/done``): the same malformed payloads *and* plausible
     well-formed lies for the iteration and step in progress (tracked from agent_1's own
     observations, which it may read). The router must deny them: had one got through, it
     would have been logged as a drop on that key or changed the parameters;
   - it also subscribes to keys agent_1 may not read (agent_0's observation and action) and
     counts what arrives there (must stay 0).

It never sends a well-formed message that a receiver could accept on a key it is allowed to
use (a correct-looking LinkMsg of the activation in progress, or a CtlMsg ``error``): an
authorised neighbour can do that (docs/security.md, Limits) and it would change the run.
On exit it writes what it sent and saw to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh  # only for the exception type of a refused open
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

from agent_node.secure_sum import public_bytes
from bus import (
    ActionMsg,
    Bus,
    DecodeError,
    KxMsg,
    LinkMsg,
    ObsMsg,
    ScaleMsg,
    action_key,
    ctl_key,
    decode,
    error_key,
    kx_key,
    link_key,
    obs_key,
    scale_key,
)
from bus.access import credentials_file, load_credentials
from run_contract.config import RunConfig
from tests.integration.test_multiprocess import forged_messages

log = logging.getLogger("soak.forger")

USER = "agent_1"
"""whose credentials the forger uses (on the 3-agent ring: links (0, 1) and (1, 2))."""


def allowed_targets(run: str) -> dict[str, str]:
    """Keys agent_1 may put -> kind of malformed payload (from ``forged_messages``)."""
    return {
        link_key(run, 0, 1, 1): "link",
        link_key(run, 1, 2, 1): "link",
        link_key(run, 0, 1, 1) + "#dtype": "dtype",  # same key, the wrong-dtype payload
        scale_key(run, 1): "scale",
        kx_key(run, 1): "kx",
        action_key(run, 1): "action",
        error_key(run, "agent_1"): "ctl",
    }


def denied_targets(run: str) -> dict[str, str]:
    """Keys agent_1 may not put -> kind of malformed payload."""
    return {
        action_key(run, 0): "action",
        action_key(run, 2): "action",
        link_key(run, 0, 1, 0): "link",
        link_key(run, 1, 2, 2): "link",
        link_key(run, 0, 2, 0): "link",
        link_key(run, 0, 2, 2): "link",
        obs_key(run, 0): "obs",
        obs_key(run, 1): "obs",
        obs_key(run, 2): "obs",
        scale_key(run, 0): "scale",
        scale_key(run, 2): "scale",
        kx_key(run, 0): "kx",
        kx_key(run, 2): "kx",
        ctl_key(run, "done"): "ctl",
        error_key(run, "agent_0"): "ctl",
        error_key(run, "env"): "ctl",
    }


def plausible_lies(cfg: RunConfig, k: int, t: int) -> list[tuple[str, bytes]]:
    """Well-formed messages for iteration k, step t (and the activations of k) on keys only
    *other* processes may put: each would be accepted (or dropped and logged as a duplicate)
    if the router let it through."""
    run, b, n, m = cfg.run_id, cfg.episodes, cfg.agents, cfg.samples
    dim = 4 * n + 2
    out: list[tuple[str, bytes]] = []
    for q in (0, 2):
        for s in (t, t + 1):
            out.append((action_key(run, q), ActionMsg(k, s, q, np.zeros(b, np.int64)).encode()))
        obs = ObsMsg(
            k,
            t + 1,
            np.zeros((b, dim), np.float32),
            np.zeros(b, np.float32),
            np.zeros(b, bool),
            np.zeros(b, bool),
            np.zeros((b, dim), np.float32),
            np.zeros((b, n), np.int64),
        )
        out.append((obs_key(run, q), obs.encode()))
    r = np.zeros((n, m), np.float32)
    for a in range(cfg.update.admm_activations):
        out.append((link_key(run, 0, 1, 0), LinkMsg(k, a, 0, (0, 1), r).encode()))
        out.append((link_key(run, 1, 2, 2), LinkMsg(k, a, 2, (1, 2), r).encode()))
    rng = np.random.default_rng(k)
    for q in (0, 2):
        # a valid curve point: had the router let it in before the genuine key, the forger
        # would stand in the middle of agent q's key exchange (and the run would change)
        key = np.frombuffer(public_bytes(X25519PrivateKey.generate()), np.uint8)
        for kk in (k, k + 1):
            share = rng.integers(0, 256, 16, dtype=np.uint8)
            tags = rng.integers(0, 256, (n, 16), dtype=np.uint8)
            out.append((scale_key(run, q), ScaleMsg(kk, q, share, tags).encode()))
            out.append((kx_key(run, q), KxMsg(kk, q, key.copy()).encode()))
    return out


def refused(endpoint: str, **auth: str) -> bool:
    """True if the router refuses a session with these credentials at open."""
    bus = Bus.client(endpoint, name="outsider", **auth)
    try:
        bus.open()
    except zenoh.ZError:
        return True
    bus.close()
    return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--endpoint", required=True)
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--period", type=float, default=0.25, help="seconds between rounds")
    p.add_argument("--max-s", type=float, default=900.0, help="hard bound on the forging")
    p.add_argument("--max-rounds", type=int, default=4000)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    cfg = RunConfig.load(args.run_dir / "config.json")
    run = cfg.run_id
    creds = load_credentials(credentials_file(args.run_dir / "credentials", USER))
    stats: dict = {"user": USER, "rounds": 0, "sent_allowed": {}, "sent_denied": {}}
    bus = Bus.client(args.endpoint, name="forger", **creds)
    bus.open(retry_s=120)  # the router may still be starting
    # a second session of agent_1 only reads: a session delivers its own puts to its own
    # subscribers locally, without the router, so reading and forging must not share one
    reader = Bus.client(args.endpoint, name="reader", **creds)
    try:
        reader.open(retry_s=10)
        # the router is up and accepts agent_1: now an outsider must be refused
        stats["refused_at_start"] = {
            "no credentials": refused(args.endpoint),
            "wrong password": refused(args.endpoint, user=USER, password="x" + creds["password"]),
            "unknown user": refused(args.endpoint, user="mallory", password=creds["password"]),
        }
        own_obs, spy = obs_key(run, 1), [obs_key(run, 0), action_key(run, 0)]
        for key in (own_obs, *spy):
            reader.subscribe(key)
        forged = forged_messages(cfg)
        allowed, denied = allowed_targets(run), denied_targets(run)
        seen_spy = dict.fromkeys(spy, 0)
        k = t = -1
        own_seen = own_bad = 0
        started = time.monotonic()
        while (
            not stop.is_set()
            and stats["rounds"] < args.max_rounds
            and time.monotonic() - started < args.max_s
        ):
            while (got := reader.recv(own_obs, timeout=0)) is not None:
                own_seen += 1
                try:
                    msg = decode(got[1], ObsMsg)
                except DecodeError:  # only a forged obs (the router let one in) can be bad
                    own_bad += 1
                    continue
                k, t = msg.iteration, msg.step
            for key in spy:
                while reader.recv(key, timeout=0) is not None:
                    seen_spy[key] += 1
            for target, kind in allowed.items():
                key = target.split("#")[0]
                for payload in forged[kind]:
                    bus.put(key, payload)
                stats["sent_allowed"][key] = stats["sent_allowed"].get(key, 0) + len(forged[kind])
            for key, kind in denied.items():
                for payload in forged[kind]:
                    bus.put(key, payload)
                stats["sent_denied"][key] = stats["sent_denied"].get(key, 0) + len(forged[kind])
            if k >= 0:
                for key, payload in plausible_lies(cfg, k, t):
                    bus.put(key, payload)
                    stats["sent_denied"][key] = stats["sent_denied"].get(key, 0) + 1
            stats["rounds"] += 1
            stop.wait(args.period)
        stats["own_obs_received"] = own_seen
        stats["own_obs_malformed"] = own_bad
        stats["last_seen"] = [k, t]
        stats["denied_received"] = seen_spy
    finally:
        reader.close()
        bus.close()
        args.out.write_text(json.dumps(stats, indent=2, sort_keys=True) + "\n")
    log.info("forger done: %d rounds", stats["rounds"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
