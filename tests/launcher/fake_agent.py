"""Test helper process: a fake agent that speaks docs/protocol.md but does not learn.

Usage (the agent process's CLI)::

    python fake_agent.py --config <run-dir>/config.json --run-dir <run-dir>
        --connect tcp/127.0.0.1:PORT --id Q

It subscribes to its own observation key, declares ``alive/agent/<q>`` and answers every step
with :func:`fake_actions` (deterministic in (seed, q, iteration, step)). It checks what it
receives (its own slice only, steps in order, ``last_action`` holding its own last action) and
exits 2 on a protocol violation, 0 after the last iteration. It writes the sums of its own
rewards per iteration (mean over the B episodes) to ``<run-dir>/agent_<q>/fake_returns.json``.

Test knobs (environment variables):

- ``FAKE_AGENT_DELAY_S``: sleep this long before each action (slows the run down);
- ``FAKE_AGENT_DIE``: ``"q:k:t"``: agent q SIGKILLs itself on receiving step t of iteration k.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from bus import (
    ActionMsg,
    Bus,
    CtlMsg,
    DropCounter,
    ObsMsg,
    action_key,
    alive_key,
    all_error_keys,
    obs_key,
)
from bus.access import credentials_from_env
from env_server import BatchedEnv
from run_contract.config import RunConfig

log = logging.getLogger("fake_agent")


def fake_actions(seed: int, q: int, k: int, t: int, b: int, n_actions: int) -> np.ndarray:
    """Agent q's (B,) actions at step t of iteration k: a pure function of its arguments."""
    rng = np.random.default_rng([seed, q, k, t])
    return rng.integers(0, n_actions, size=b, dtype=np.int64)


class ProtocolViolation(RuntimeError):
    pass


class RunStopped(RuntimeError):
    """Another process published ``ctl/error``."""


def _recv_obs(bus: Bus, key: str, error_key: str, timeout: float) -> tuple[str, bytes] | None:
    """The next observation, polling ``ctl/error`` every 0.1 s (bounded by ``timeout``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        item = bus.recv(key, timeout=0.1)
        if item is not None:
            return item
        err = bus.recv(error_key, timeout=0)
        if err is not None:
            raise RunStopped(str(CtlMsg.decode(err[1]).body))
    return None


def _die_at() -> tuple[int, int, int] | None:
    spec = os.environ.get("FAKE_AGENT_DIE", "")
    if not spec:
        return None
    q, k, t = (int(x) for x in spec.split(":"))
    return q, k, t


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise ProtocolViolation(what)


def run(cfg: RunConfig, run_dir: Path, bus: Bus, q: int) -> None:
    """Answer every step of every iteration; write the own-reward sums."""
    env = BatchedEnv(cfg.task, 1, 0, backend="vector", **cfg.env_kwargs())
    n_actions, obs_dim = env.n_actions[q], env.obs_dims[q]
    b, n = cfg.episodes, cfg.agents
    delay = float(os.environ.get("FAKE_AGENT_DELAY_S", "0") or 0)
    die = _die_at()
    drops = DropCounter(f"fake_agent_{q}")
    key = obs_key(cfg.run_id, q)
    error_key = all_error_keys(cfg.run_id)
    bus.subscribe(key)
    bus.subscribe(error_key)
    bus.declare_token(alive_key(cfg.run_id, "agent", q))
    returns = []
    for k in range(cfg.iterations):
        total = np.zeros(b)
        sent = None
        for t in range(cfg.steps + 1):
            item = _recv_obs(bus, key, error_key, cfg.step_timeout_s + 30)
            _check(item is not None, f"no observation for iteration {k} step {t}")
            msg = drops.decode(item[1], ObsMsg, item[0], shape={"obs": (b, obs_dim)})
            _check(msg is not None, f"malformed observation at iteration {k} step {t}")
            _check((msg.iteration, msg.step) == (k, t), f"got {msg.iteration}/{msg.step}")
            _check(msg.last_action.shape == (b, n), "last_action shape")
            if sent is None:
                _check(bool(np.all(msg.last_action == -1)), "last_action at t=0 must be -1")
            else:
                _check(bool(np.array_equal(msg.last_action[:, q], sent)), "own last action")
            total += msg.reward
            if die is not None and die == (q, k, t):
                os.kill(os.getpid(), signal.SIGKILL)
            if t == cfg.steps:
                break
            if delay:
                time.sleep(delay)
            sent = fake_actions(cfg.seed, q, k, t, b, n_actions)
            out = ActionMsg(iteration=k, step=t, sender=q, action=sent)
            bus.put(action_key(cfg.run_id, q), out.encode())
        returns.append(float(total.mean()))
    out_dir = run_dir / f"agent_{q}"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "fake_returns.json").write_text(json.dumps(returns))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fake_agent")
    p.add_argument("--config", required=True, type=Path)
    p.add_argument("--run-dir", required=True, type=Path)
    p.add_argument("--connect", required=True)
    p.add_argument("--id", required=True, type=int)
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    cfg = RunConfig.load(args.config)
    auth = credentials_from_env()  # the launcher's embedded router authenticates
    with Bus.client(args.connect, name=f"fake_agent_{args.id}", **auth).open(retry_s=10) as bus:
        try:
            run(cfg, args.run_dir, bus, args.id)
        except ProtocolViolation as exc:
            log.error("agent %d: protocol violation: %s", args.id, exc)
            return 2
        except RunStopped as exc:
            log.error("agent %d: run stopped: %s", args.id, exc)
            return 3
    log.info("agent %d: done", args.id)
    return 0


if __name__ == "__main__":
    sys.exit(main())
