"""The env server process: B copies of the task stepped in lockstep for the agents over the bus.

Run it as ``python -m env_server.server --config <run-dir>/config.json --run-dir <run-dir>
--connect tcp/127.0.0.1:PORT`` (docs/protocol.md). Per iteration k it resets its B copies with
seed ``seed * 1_000_003 + k``, publishes to agent q only q's own observation slice and reward
(plus done flags and the last joint action), collects every agent's action for each step and
appends one line to ``<run-dir>/env_server/returns.jsonl``. ``--resume-from K`` starts at
iteration K (the reset seed depends only on the run seed and k, so k is the whole state).

Exit codes (run_contract.plumbing.ExitCode): 0 after the last iteration; 3 when a peer fails
the run (an agent lost, a step timeout, an error reported by a peer); 1 on its own failure (a
config it cannot load or use, no router); 128 + signal number on SIGTERM / SIGINT.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from bus import (
    ActionMsg,
    Bus,
    ConnectError,
    CtlMsg,
    DecodeError,
    DropCounter,
    ObsMsg,
    action_key,
    alive_key,
    all_action_keys,
    all_alive_keys,
    all_error_keys,
    ctl_key,
    error_key,
    obs_key,
)
from bus.control import peer_error
from bus.schemas import SENDER, STALE, VALUE
from env_server.batched import StepResult, open_env
from run_contract.cli import DefaultsHelpFormatter
from run_contract.config import RunConfig
from run_contract.plumbing import (
    ExitCode,
    StopFlag,
    log_safe,
    on_stop_signals,
    setup_logging,
    signal_exit_code,
)
from run_contract.roles import agent_name
from run_contract.rundir import open_private, private_dir, truncate_jsonl
from run_contract.spaces import blank_joint_actions
from run_contract.tensorboard import ScalarWriter

log = logging.getLogger("env_server")

SOURCE = "env"
"""``source`` of the control messages this process publishes."""
PROCESS = "env_server"
"""the process's folder, log, drop-counter and TensorBoard name."""
POLL_S = 0.1
"""Longest uninterrupted wait: every blocking wait is sliced so signals act promptly."""
LINGER_S = 2.0
"""After the last iteration, wait at most this long for the agents to leave (lets the last
messages drain before the session closes)."""


class RunFailure(RuntimeError):
    """The run cannot go on (agent lost, timeout, peer error); the message names the cause."""


class Stopped(RuntimeError):
    """A signal asked the process to stop."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Peers:
    """Liveliness of the processes the env server serves (agents or the central learner).

    Fed by a :meth:`bus.Bus.watch_tokens` callback on a zenoh thread; read by the main loop.
    """

    def __init__(self, keys: dict[str, str]) -> None:
        self.names = keys  # token key -> process name
        self._present: set[str] = set()
        self._lost: list[str] = []
        self._lock = threading.Lock()
        self.finished = False  # after the last iteration, leaving is expected

    def on_token(self, key: str, alive: bool) -> None:
        """Liveliness callback: record an expected token appearing or disappearing."""
        if key not in self.names:
            return
        with self._lock:
            if alive:
                self._present.add(key)
            elif key in self._present:
                self._present.discard(key)
                self._lost.append(key)
        level = logging.INFO if alive or self.finished else logging.WARNING
        log.log(level, "%s %s", self.names[key], "is alive" if alive else "left")

    def missing(self) -> list[str]:
        """Names of the expected processes whose token is not present now."""
        with self._lock:
            return sorted(self.names[k] for k in self.names if k not in self._present)

    def lost(self) -> list[str]:
        """Names of the processes whose token disappeared after it had been seen."""
        with self._lock:
            return [self.names[k] for k in self._lost]


class EnvServer:
    """The server loop over an open :class:`bus.Bus` (see the module docstring)."""

    def __init__(
        self,
        cfg: RunConfig,
        run_dir: Path,
        bus: Bus,
        stop: StopFlag,
        start: int = 0,
        drops: DropCounter | None = None,
    ) -> None:
        self.cfg = cfg
        self.first = start
        """the first iteration to run (> 0 when resuming: the envs are reset from
        ``cfg.reset_seed(k)`` at every iteration, so k is all the state there is)."""
        self.run = cfg.run_id
        self.n = cfg.agents
        self.b = cfg.episodes
        self.chunks = cfg.rollout_chunks
        self.bc = cfg.chunk_episodes
        self.bus = bus
        self.stop = stop
        # one counter with the bus's own (queue overflows), so the drop counts have them all
        self.drops = DropCounter(PROCESS) if drops is None else drops
        self.run_dir, self.out_dir = run_dir, run_dir / PROCESS
        # chunk c holds copies c·B/C .. (c+1)·B/C − 1 of the one batch, with their own seeds
        self.envs = [open_env(cfg, self.bc, first_copy=c * self.bc) for c in range(self.chunks)]
        self.env = self.envs[0]
        self._early: dict[tuple[int, int], dict[int, np.ndarray]] = {}
        """actions that arrived for a later (step, chunk) than the one being collected."""
        if self.env.n_agents != self.n:
            raise ValueError(f"env has {self.env.n_agents} agents, config says {self.n}")
        self.action_spaces = self.env.action_spaces
        self.box = self.env.box
        """d for box action spaces (float32 actions (B, d) per agent), None for discrete."""
        self.action_shape = (self.bc,) if self.box is None else (self.bc, self.box)
        self.action_sub = all_action_keys(self.run)
        self.error_sub = all_error_keys(self.run)
        self.peers = Peers(self._peer_keys())
        self.t0 = 0.0
        self.last_line: dict[str, Any] = {}

    # ------------------------------------------------------------------ set-up

    def _peer_keys(self) -> dict[str, str]:
        mode = self.cfg.mode
        return {
            alive_key(self.run, mode.token_role, q): mode.learner_name(q)
            for q in mode.learner_ids(self.n)
        }

    def _peer_role(self) -> str:
        return self.cfg.mode.token_role

    def start(self) -> None:
        """Subscribe, declare ``alive/env/0``, and wait until every peer's token is present."""
        self.bus.subscribe(self.action_sub)
        self.bus.subscribe(self.error_sub)
        self.bus.watch_tokens(all_alive_keys(self.run, self._peer_role()), self.peers.on_token)
        self.bus.declare_token(alive_key(self.run, "env", 0))
        log.info("waiting for %s (start_timeout_s=%s)", ", ".join(self.peers.missing()),
                 self.cfg.start_timeout_s)  # fmt: skip
        deadline = time.monotonic() + self.cfg.start_timeout_s
        while self.peers.missing():
            self._check_stop()
            self._check_peer_errors()
            if time.monotonic() >= deadline:
                raise RunFailure(
                    f"start timeout: {', '.join(self.peers.missing())} not alive after "
                    f"{self.cfg.start_timeout_s} s"
                )
            time.sleep(POLL_S / 2)
        log.info("all %d peers alive, starting", len(self.peers.names))

    # ------------------------------------------------------------------ checks

    def _check_stop(self) -> None:
        if self.stop.is_set():
            raise Stopped(self.stop.signum or signal.SIGTERM)

    def _check_peer_errors(self) -> None:
        """Raise RunFailure if a peer reported an error on its ``ctl/error/<source>`` key
        (malformed ones, and ones naming another source, are drops)."""
        msg = peer_error(self.bus, self.error_sub, self.drops, own=SOURCE)
        if msg is not None:
            raise RunFailure(f"{msg.source} reported an error: {log_safe(msg.body['reason'])}")

    def _check_alive(self, k: int, t: int) -> None:
        lost = self.peers.lost()
        if lost:
            raise RunFailure(
                f"lost {', '.join(lost)} (liveliness token disappeared) at iteration {k} step {t}"
            )

    # ------------------------------------------------------------------ actions

    def _sender_of_key(self, key: str) -> int | None:
        parts = key.split("/")
        try:
            return int(parts[-2])
        except (IndexError, ValueError):
            return None

    def _decode_action(self, key: str, payload: bytes, k: int) -> ActionMsg | None:
        """A valid action of iteration k (any step and chunk), or None after counting the
        drop."""
        msg = self.drops.decode(
            payload,
            ActionMsg,
            key,
            shape={"action": self.action_shape},
            dtypes={"action": "<i8" if self.box is None else "<f4"},
            senders=range(self.n),
            match={"iteration": k},
        )
        if msg is None:
            return None
        if msg.chunk >= self.chunks:
            what = f"chunk {msg.chunk} >= rollout_chunks {self.chunks}"
            self.drops.drop(DecodeError(VALUE, what), key)
            return None
        if msg.step >= self.cfg.steps:
            self.drops.drop(DecodeError(STALE, f"step {msg.step} >= T = {self.cfg.steps}"), key)
            return None
        if key != action_key(self.run, msg.sender):
            what = f"sender {msg.sender} on key of agent {self._sender_of_key(key)}"
            self.drops.drop(DecodeError(SENDER, what), key)
            return None
        if self.box is None and np.any(msg.action >= self.env.n_actions[msg.sender]):
            limit = self.env.n_actions[msg.sender]
            self.drops.drop(DecodeError(VALUE, f"action >= {limit}"), key)
            return None
        return msg

    def collect(self, k: int, t: int, timeout: float, c: int = 0) -> np.ndarray:
        """The joint action (B/C, N) of chunk c of step t of iteration k: one action message
        per agent. With C > 1 an agent may already answer a later chunk (it got that
        observation earlier): such actions wait in ``_early``, anything behind is stale."""
        actions = blank_joint_actions(self.action_spaces, self.bc)
        early = self._early.pop((t, c), {})
        for sender, action in early.items():
            actions[:, sender] = action
        got: set[int] = set(early)
        here = t * self.chunks + c

        def check() -> None:
            self._check_stop()
            self._check_peer_errors()
            self._check_alive(k, t)

        def timed_out() -> RunFailure:
            missing = ", ".join(agent_name(q) for q in range(self.n) if q not in got)
            return RunFailure(
                f"step timeout: no action from {missing} at iteration {k} step {t}"
                f"{f' chunk {c}' if self.chunks > 1 else ''} within {timeout:g} s"
            )

        arriving = self.bus.messages(
            self.action_sub, timeout, check=check, timed_out=timed_out, poll_s=POLL_S
        )
        while len(got) < self.n:
            item = next(arriving)
            msg = self._decode_action(*item, k)
            if msg is None:
                continue
            there = msg.step * self.chunks + msg.chunk
            # the env has published observations up to here + C − 1 only
            if there < here or there >= here + self.chunks:
                what = f"action of step {msg.step} chunk {msg.chunk} while at step {t} chunk {c}"
                self.drops.drop(DecodeError(STALE, what), item[0])
                continue
            slot = self._early.setdefault((msg.step, msg.chunk), {}) if there > here else None
            if msg.sender in (got if slot is None else slot):
                what = f"duplicate action of step {msg.step} chunk {msg.chunk}"
                self.drops.drop(DecodeError(STALE, what), item[0])
                continue
            if slot is not None:
                slot[msg.sender] = msg.action
                continue
            actions[:, msg.sender] = msg.action
            got.add(msg.sender)
        return actions

    # ------------------------------------------------------------------ observations

    def publish(self, k: int, t: int, res: StepResult, last_action: np.ndarray, c: int = 0) -> None:
        """Send agent q only its own slice of chunk c of step t (outcome of step t-1, obs to
        act on): its observation, reward and episode flags."""
        for q in range(self.n):
            msg = ObsMsg(
                iteration=k,
                step=t,
                obs=res.obs[q],
                reward=res.rewards[:, q],
                terminated=res.terminated[:, q],
                truncated=res.truncated[:, q],
                final_obs=res.final_obs[q],
                last_action=last_action,
                chunk=c,
            )
            self.bus.put(obs_key(self.run, q), msg.encode())

    def _reset(self, k: int, c: int = 0) -> StepResult:
        obs = self.envs[c].reset(seed=self.cfg.reset_seed(k))
        zeros = np.zeros((self.bc, self.n), dtype=np.float32)
        false = np.zeros((self.bc, self.n), dtype=bool)
        return StepResult(obs, zeros, false, false, obs)

    def _step_timeout(self, t: int) -> float:
        """Step 0 waits for the agents' update too (ADMM), so it gets the update budget."""
        return self.cfg.step_budget_s(t)

    # ------------------------------------------------------------------ iterations

    def iteration(self, k: int, out: IO[str] | None = None) -> np.ndarray:
        """Run iteration k; return the (B, N) sums of rewards within it. With ``out``, its
        returns line is written before the last observation goes out, so no agent completes an
        iteration whose line is missing (what resuming relies on).

        With C chunks the steps are pipelined: chunk c's next observation goes out as soon as
        its actions are in and it is stepped, so the env steps one chunk while the agents act
        on the others."""
        chunks, bc, steps = range(self.chunks), self.bc, self.cfg.steps
        res = [self._reset(k, c) for c in chunks]
        last = [blank_joint_actions(self.action_spaces, bc) for _ in chunks]
        totals = np.zeros((self.b, self.n), dtype=np.float64)
        self._early = {}
        for c in chunks:
            self.publish(k, 0, res[c], last[c], c)
        for t in range(steps):
            for c in chunks:
                last[c] = self.collect(k, t, self._step_timeout(t), c)
                res[c] = self.envs[c].step(last[c])
                totals[c * bc : (c + 1) * bc] += res[c].rewards
                if t + 1 < steps:
                    self.publish(k, t + 1, res[c], last[c], c)
        if out is not None:
            self.record(out, k, totals)
        for c in chunks:
            self.publish(k, steps, res[c], last[c], c)
        return totals

    def record(self, out: IO[str], k: int, totals: np.ndarray) -> dict[str, Any]:
        """Append iteration k's line to returns.jsonl (flushed) and return it."""
        line = {
            "iteration": k,
            "team_return": float(totals.sum(axis=1).mean()),
            "agent_returns": [float(x) for x in totals.mean(axis=0)],
            "env_steps": self.b * self.cfg.steps * (k + 1),
            "wall_s": round(time.monotonic() - self.t0, 4),
            "drops": self.drops.counts,
        }
        out.write(json.dumps(line) + "\n")
        out.flush()
        self.last_line = line
        return line

    def _recorded_wall_s(self, path: Path) -> float:
        if self.first == 0:
            return 0.0
        try:
            return float(json.loads(path.read_text(encoding="utf-8").splitlines()[-1])["wall_s"])
        except (OSError, IndexError, ValueError, KeyError, TypeError) as exc:
            log.warning("%s: no wall time to continue from (%s); wall_s restarts at 0", path, exc)
            return 0.0

    def loop(self) -> None:
        """Every iteration, one returns line and one ``ctl/done`` each."""
        private_dir(self.out_dir)  # 0700, its files 0600: every agent's return is in them
        path = self.out_dir / "returns.jsonl"
        truncate_jsonl(path, self.first)
        # a resumed run's wall_s continues from the last recorded line
        self.t0 = time.monotonic() - self._recorded_wall_s(path)
        # the team's return only: each agent's own return stays in its own (private) scalars
        tb = ScalarWriter(self.run_dir, PROCESS, self.first) if self.cfg.tensorboard else None
        try:
            with open_private(path, "a", encoding="utf-8") as out:
                for k in range(self.first, self.cfg.iterations):
                    self.iteration(k, out)
                    line = self.last_line
                    if tb is not None:  # before ctl/done: a kill re-does k, never skips it
                        team = {"rollout/team_return": line["team_return"]}
                        tb.write(k, {**team, "env/drops": float(self.drops.total)})
                    self.bus.put(ctl_key(self.run, "done"), CtlMsg.done(k, SOURCE).encode())
                    log.info(
                        "iteration %d: team_return %.4f, env_steps %d, drops %d",
                        k,
                        line["team_return"],
                        line["env_steps"],
                        self.drops.total,
                    )
        finally:
            if tb is not None:
                tb.close()

    def linger(self) -> None:
        """Wait (at most LINGER_S) until the peers have left, so the last messages drain."""
        self.peers.finished = True
        deadline = time.monotonic() + LINGER_S
        while len(self.peers.missing()) < len(self.peers.names) and time.monotonic() < deadline:
            if self.stop.is_set():
                return
            time.sleep(POLL_S / 2)

    def fail(self, reason: str) -> None:
        """Log the failure and tell every process on ``ctl/error``."""
        publish_failure(self.bus, self.run, reason)

    def run_all(self) -> int:
        """Start, run every iteration; the process exit code."""
        try:
            self.start()
            self.loop()
        except Stopped as stop:
            log.warning("stopping on %s", stop)
            return signal_exit_code(stop.signum)
        except RunFailure as exc:
            self.fail(str(exc))
            return ExitCode.PEER_FAILURE
        except Exception as exc:  # its own failure: the traceback here, the reason to the peers
            log.exception("the env server failed")
            self.fail(f"{type(exc).__name__}: {exc}")
            return ExitCode.FAILURE
        self.linger()
        log.info("done: %d iterations, %d dropped messages %s", self.cfg.iterations,
                 self.drops.total, self.drops.counts)  # fmt: skip
        return ExitCode.OK

    def close(self) -> None:
        for env in self.envs:
            env.close()


def publish_failure(bus: Bus, run: str, reason: str) -> None:
    """Log the env server's fatal error and put it on ``ctl/error/env`` for every process."""
    log.error("%s", reason)
    try:
        bus.put(error_key(run, SOURCE), CtlMsg.error(reason, SOURCE).encode())
    except Exception as exc:  # the session may be gone; the exit code still tells
        log.debug("could not publish the error: %s", exc)


# ---------------------------------------------------------------------- CLI


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="env_server.server",
        description="MATRPO env server: steps B episodes in lockstep for the agents over Zenoh "
        "(docs/protocol.md).",
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--config", required=True, type=Path, help="the run's config.json (RunConfig)")
    p.add_argument("--run-dir", required=True, type=Path, help="run directory for outputs")
    p.add_argument(
        "--connect", required=True, help="zenoh router endpoint, e.g. tcp/127.0.0.1:7447"
    )
    p.add_argument("--log-level", default="INFO", help="python log level")
    p.add_argument("--resume-from", type=int, default=0, metavar="K",
                   help="start at iteration K (lines of iterations >= K are removed from "
                   "returns.jsonl first); matrpo-run --resume picks K "
                   "(default: 0, from the start)")  # fmt: skip
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point (see the module docstring for exit codes)."""
    args = parse_args(argv)
    setup_logging(args.log_level)
    if args.resume_from < 0:  # as the agents refuse it
        log.error("--resume-from %d: must be >= 0", args.resume_from)
        return ExitCode.USAGE
    stop = StopFlag()
    on_stop_signals(stop)
    try:
        cfg = RunConfig.load(args.config)
    except (OSError, ValueError, TypeError) as exc:
        log.error("cannot load config %s: %s", args.config, exc)
        return ExitCode.FAILURE
    log.info("resolved config: %s", json.dumps(cfg.to_dict(), sort_keys=True))
    # $MATRPO_CREDENTIALS: this process's user/password for an authenticating router
    drops = DropCounter(PROCESS)
    try:
        bus = Bus.connect_process(
            args.connect, PROCESS, drops, retry_s=cfg.start_timeout_s, stopped=stop.is_set
        )
    except ConnectError as exc:
        if stop.is_set():  # asked to stop while the router was not up yet
            log.warning("exited on %s", signal.Signals(stop.signum).name)
            return signal_exit_code(stop.signum)
        log.error("%s", exc)
        return ExitCode.FAILURE
    server = None
    try:
        server = EnvServer(cfg, args.run_dir, bus, stop, start=args.resume_from, drops=drops)
        code = server.run_all()
    except Exception as exc:  # before the server exists (a bad config, an env that fails to
        # open): the reason to the peers, and the traceback here unless the config said it all
        if isinstance(exc, ValueError):
            reason = f"bad configuration: {exc}"
        else:
            log.exception("the env server could not start")
            reason = f"{type(exc).__name__}: {exc}"
        publish_failure(bus, cfg.run_id, reason)
        code = ExitCode.FAILURE
    finally:
        if server is not None:
            server.close()
        bus.close()
    if stop.is_set():
        log.warning("exited on %s", signal.Signals(stop.signum).name)
        return signal_exit_code(stop.signum)
    return code


if __name__ == "__main__":
    sys.exit(main())
