"""The agent process: one learner as its own OS process, talking over the bus.

`python -m agent_node.process --id Q --config RUN/config.json --run-dir RUN --connect ENDPOINT`
(console script `matrpo-agent`). Agent q subscribes only to its own observation key, its
links' keys, the other agents' public keys and masked shares of the secure sum, and control
errors; it publishes only its action, its link messages (signed log-ratios r), its public key
(once) and its masked shares (`agent_node.secure_sum`). The centralized baseline learner runs the
same loop with role 'centralized' (`agent_node.central`): it reads every observation key and
answers for every agent.

The protocol is docs/protocol.md. The computation is `agent_node.agent.Agent`'s, called in
exactly the order of `agent_node.inprocess`, so both give the same parameters.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agent_node.admm import copies_ratio_bound, implausible_link_ratios, link_ratio_bound
from agent_node.agent import Agent, load_checkpoint, timed
from agent_node.secure_sum import InvalidKey, SecureSum, implausible_total
from agent_node.steps import (
    act_on,
    make_learner,
    needs_secure_sum,
    own_scale,
    record_step,
    scale_mode,
    team_scale,
)
from bus import (
    ActionMsg,
    Bus,
    ConnectError,
    CtlMsg,
    DropCounter,
    KxMsg,
    LinkMsg,
    ObsMsg,
    ScaleMsg,
    action_key,
    alive_key,
    all_error_keys,
    error_key,
    kx_key,
    link_key,
    obs_key,
    scale_key,
)
from bus.control import peer_error
from bus.schemas import TAG_BYTES, VALUE, DecodeError, Message, decode
from run_contract import rundir
from run_contract.cli import DefaultsHelpFormatter
from run_contract.config import RunConfig
from run_contract.options import AdvScale, OtherHeads
from run_contract.plumbing import (
    ExitCode,
    exit_on_stop_signal,
    log_safe,
    on_stop_signals,
    setup_logging,
)
from run_contract.roles import CENTRAL, Mode
from run_contract.spaces import box_dim
from run_contract.tensorboard import ScalarWriter
from topology import incident_edges, other_end, rounds_of, run_graph, schedule

POLL_S = 0.05
"""how often a waiting loop checks for peer failures between messages."""
OBS_MARGIN_S = 2.0
"""an agent waits for observation t+1 as long as the env server waits for the actions of step
t, plus this: the env server started waiting first, so when an agent is silent in the rollout
the env server's error (naming it) comes before the other agents blame the env server."""
LOST_GRACE_S = 1.0
"""after the token of the peer being waited on disappears, how long its last message may still
arrive (a peer that sent its last message and exited is not a failure)."""


def join_chunks(msgs: Sequence[ObsMsg]) -> ObsMsg:
    """One view's observation messages of the C chunks of a step as one message of all B
    episodes (chunk c holds episodes c·B/C .. (c+1)·B/C − 1)."""
    first = msgs[0]

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(m, name) for m in msgs], axis=0)

    return ObsMsg(
        first.iteration,
        first.step,
        cat("obs"),
        cat("reward"),
        cat("terminated"),
        cat("truncated"),
        cat("final_obs"),
        cat("last_action"),
    )


def _octets(data: bytes) -> np.ndarray:
    """Bytes as the uint8 array a message field holds."""
    return np.frombuffer(data, dtype=np.uint8).copy()


class PeerFailure(RuntimeError):
    """A peer died, reported an error, or stayed silent past its timeout."""


class AgentProcess:
    """The bus loop around one `Agent` (or the centralized learner)."""

    def __init__(
        self,
        cfg: RunConfig,
        run_dir: Path,
        bus: Bus,
        agent_id: int,
        drops: DropCounter | None = None,
    ) -> None:
        self.cfg, self.run_dir, self.bus, self.role = cfg, run_dir, bus, cfg.mode
        self.q = agent_id
        self.name = cfg.learner_name(agent_id)
        self.log = logging.getLogger(f"agent_node.{self.name}")
        # one counter with the bus's own (queue overflows), so the drops metric has them all
        self.drops = DropCounter(self.name) if drops is None else drops
        self.out_dir = rundir.private_dir(run_dir / self.name)  # 0700, its files 0600
        self.graph = run_graph(cfg)
        self.lost: set[str] = set()
        """peers (process names: "agent_1", "env_server") whose liveliness token disappeared."""
        self._lost_lock = threading.Lock()
        self.agent: Agent | None = None
        self.first = 0
        """the first iteration this process runs (its resume point)."""
        self.secure: SecureSum | None = None
        """this process's end of the secure sum, from its first `scale` on."""
        # which agents' observations this process reads and whose actions it sends
        self.views = self.role.views(agent_id, cfg.agents)

    # ------------------------------------------------------------------ failures

    def check(self) -> None:
        """Raise if a peer reported a fatal error on its ctl/error/<source> key."""
        msg = peer_error(self.bus, self._ctl_error, self.drops, own=self.name)
        if msg is not None:
            raise PeerFailure(f"{msg.source} failed: {log_safe(msg.body['reason'])}")

    def wait(
        self,
        key: str,
        expect: type[Message],
        timeout: float,
        what: str,
        peer: str,
        accept: Callable[[Any], str | None] | None = None,
        **validate: Any,
    ) -> Any:
        """The next valid message from process `peer` on subscription `key`; malformed ones are
        counted drops. `accept` (optional) is a plausibility check of a well-formed message: it
        returns None to accept it, else the reason, and the message is a counted `value` drop
        naming the key and `peer`, and the wait goes on. Raises PeerFailure naming `peer` if its
        liveliness token disappears (and nothing arrives within LOST_GRACE_S) or after `timeout`
        seconds without an acceptable message (saying how many it dropped)."""
        begun = time.monotonic()
        lost_at: float | None = None
        dropped: Counter[str] = Counter()

        def check() -> None:
            nonlocal lost_at
            try:
                self.check()
            except PeerFailure as err:
                # timeouts cascade along chains of waiting agents: say whom this one waited for,
                # so the report leads from the first timeout back to the silent process
                waited = time.monotonic() - begun
                raise PeerFailure(
                    f"{err} [{self.name} had waited {waited:.1f} s for {what} from {peer}]"
                ) from None
            now = time.monotonic()
            if lost_at is None and peer in self.lost:
                lost_at = now
            if lost_at is not None and now - lost_at > LOST_GRACE_S:
                raise PeerFailure(
                    f"{self.name}: lost {peer} (liveliness token disappeared) while waiting for "
                    f"{what}"
                )

        def timed_out() -> PeerFailure:
            rejected = ", ".join(f"{n} {reason}" for reason, n in sorted(dropped.items()))
            return PeerFailure(
                f"{self.name}: no {what} from {peer} within {timeout:g} s (timeout; {peer} "
                f"{'lost' if peer in self.lost else 'still alive'})"
                + (f"; dropped on {key}: {rejected}" if rejected else "")
            )

        for got in self.bus.messages(key, timeout, check=check, timed_out=timed_out, poll_s=POLL_S):
            try:
                msg = decode(got[1], expect, **validate)
            except DecodeError as err:
                self.drops.drop(err, got[0])
                dropped[err.reason] += 1
                continue
            why = accept(msg) if accept is not None else None
            if why is None:
                return msg
            self.drops.count(VALUE, got[0], f"implausible {what} from {peer}: {why}")
            dropped[VALUE] += 1
        raise AssertionError("unreachable: Bus.messages ends only by raising")

    # ------------------------------------------------------------------ setup

    def setup(self) -> None:
        cfg, bus, run = self.cfg, self.bus, self.cfg.run_id
        self._ctl_error = all_error_keys(run)
        bus.subscribe(self._ctl_error)
        for v in self.views:
            bus.subscribe(obs_key(run, v))
        peers = [alive_key(run, "env", 0)]
        if self.role.runs_admm:
            for e in incident_edges(self.graph, self.q):
                other = other_end(e, self.q)
                bus.subscribe(link_key(run, e[0], e[1], other))
                peers.append(alive_key(run, "agent", other))
            if needs_secure_sum(cfg):
                for p in range(cfg.agents):
                    if p != self.q:
                        bus.subscribe(kx_key(run, p))
                        bus.subscribe(scale_key(run, p))
                        peers.append(alive_key(run, "agent", p))
        peers = sorted(set(peers))
        for key in peers:
            # history on: a token must be seen present before its loss is reported (Bus
            # reports changes only), so a watcher that joins after the peer still sees it go
            bus.watch_tokens(key, self._on_token)
        bus.declare_token(alive_key(run, self.role.token_role, self.q))
        if not bus.wait_for_tokens(peers, cfg.start_timeout_s):
            raise PeerFailure(f"{self.name}: peers did not come up within {cfg.start_timeout_s} s")
        self.log.info("%s ready; peers %s", self.name, peers)

    def _on_token(self, key: str, alive: bool) -> None:
        if not alive:
            role, ident = key.rsplit("/", 2)[-2:]
            name = {"env": "env_server", CENTRAL: CENTRAL}.get(role, f"{role}_{ident}")
            self.log.warning("%s left (liveliness token disappeared)", name)
            with self._lost_lock:
                self.lost.add(name)

    # ------------------------------------------------------------------ iteration

    def rollout(self, k: int) -> None:
        """Act on every step's observations and record the samples (docs/protocol.md).

        With C rollout chunks the observations of a step come as C messages per view; the
        agent answers each as it arrives (so the env server can step that chunk while the
        agent acts on the next) and records the step once, in the batch's own episode order.
        """
        cfg, run, agent = self.cfg, self.cfg.run_id, self.agent
        bc = cfg.chunk_episodes
        # the joint action: int64 (B, N) choices, or float32 (B, N, d) for box action spaces
        box = box_dim([s.action for s in cfg.agent_spaces()])
        joint = (bc, cfg.agents) if box is None else (bc, cfg.agents, box)
        kind = {"last_action": "<i8" if box is None else "<f4"}
        previous: list[np.ndarray] | None = None
        for t in range(cfg.steps + 1):
            timeout = cfg.step_budget_s(t - 1) + OBS_MARGIN_S if t else self.first_obs_budget_s(k)
            chunks: list[list[ObsMsg]] = []
            for c in range(cfg.rollout_chunks):
                msgs = [
                    self.wait(
                        obs_key(run, v),
                        ObsMsg,
                        timeout,
                        f"observation {k}/{t}" + (f" chunk {c}" if cfg.rollout_chunks > 1 else ""),
                        "env_server",
                        match={"iteration": k, "step": t, "chunk": c},
                        shape={"obs": (bc, None), "last_action": joint},
                        dtypes=kind,
                    )
                    for v in self.views
                ]
                chunks.append(msgs)
                if t == cfg.steps:
                    continue
                # step 0 follows the iteration's reset; later, this chunk's rows whose episode
                # the step before ended start a new one (the policy's history restarts)
                ended = None if t == 0 else np.logical_or(msgs[0].terminated, msgs[0].truncated)
                actions = act_on(agent, [m.obs for m in msgs], ended, offset=c * bc)
                for col, v in enumerate(self.views):
                    action = ActionMsg(k, t, v, actions[:, col], chunk=c)
                    self.bus.put(action_key(run, v), action.encode())
            msgs = chunks[0]
            if len(chunks) > 1:
                msgs = [join_chunks(view) for view in zip(*chunks, strict=True)]
            if previous is not None:
                self._record(previous, msgs)
            if t == cfg.steps:
                return
            previous = [m.obs for m in msgs]

    def _record(self, previous: list[np.ndarray], msgs: list[ObsMsg]) -> None:
        m0 = msgs[0]
        record_step(
            self.agent,
            view_obs=previous,
            joint_actions=m0.last_action,
            view_rewards=[m.reward for m in msgs],
            view_terminated=[m.terminated for m in msgs],
            view_truncated=[m.truncated for m in msgs],
            view_final_obs=[m.final_obs for m in msgs],
        )

    def scale(self, k: int, sum_squares: float) -> float:
        """The advantage scale; for 'pooled', the secure sum of every agent's Σ(centred Â)²
        (`agent_node.secure_sum`): one masked share to all, every other agent's share in, and
        only the total is known (docs/protocol.md)."""
        cfg, run, n = self.cfg, self.cfg.run_id, self.cfg.agents
        local = own_scale(cfg, sum_squares, cfg.samples)
        if local is not None:
            return local
        secure = self.secure_sum(k)
        own, share, tags = secure.share(k, sum_squares)
        msg = ScaleMsg(k, self.q, _octets(share), _octets(b"".join(tags)).reshape(n, TAG_BYTES))
        self.bus.put(scale_key(run, self.q), msg.encode())
        shares = [share]
        for p in secure.peers:
            got = self.wait(
                scale_key(run, p),
                ScaleMsg,
                cfg.link_timeout_s,
                f"masked scale share of iteration {k}",
                f"agent_{p}",
                # nothing can be checked on a share itself (uniformly random): only that it is
                # agent p's, of this iteration, for this receiver
                accept=lambda m, p=p: secure.check(
                    k, p, m.share.tobytes(), m.tags[self.q].tobytes()
                ),
                match={"iteration": k},
                senders={p},
                shape={"tags": (n, TAG_BYTES)},
            )
            shares.append(got.share.tobytes())
        total = secure.total(shares)
        why = implausible_total(total, own, n)
        if why is not None:  # every share was authentic: one of the senders lied about its own
            raise PeerFailure(
                f"{self.name}: implausible secure sum of iteration {k}: {why} (an agent sent a "
                "share its masks do not explain)"
            )
        return team_scale(total, n, cfg.samples)

    def secure_sum(self, k: int) -> SecureSum:
        """This process's end of the secure sum. At the first call (iteration k, the first this
        process runs) the key exchange: a fresh X25519 key pair, its public key on `kx/<q>`,
        every other agent's public key in (a key that gives no usable secret is a `value`
        drop)."""
        if self.secure is not None:
            return self.secure
        cfg, run = self.cfg, self.cfg.run_id
        secure = SecureSum(run, self.q, cfg.agents)
        self.bus.put(kx_key(run, self.q), KxMsg(k, self.q, _octets(secure.public_key)).encode())
        for p in secure.peers:

            def usable(msg: KxMsg, p: int = p) -> str | None:
                try:
                    secure.add_peer(p, msg.public_key.tobytes())
                except InvalidKey as err:
                    return str(err)
                return None

            self.wait(
                kx_key(run, p),
                KxMsg,
                cfg.link_timeout_s,
                f"secure-sum public key (iteration {k})",
                f"agent_{p}",
                accept=usable,
                match={"iteration": k},
                senders={p},
            )
        self.secure = secure
        return secure

    def admm(self, k: int) -> None:
        cfg, run, agent = self.cfg, self.cfg.run_id, self.agent
        learner = agent.learner(incident_edges(self.graph, self.q))
        rounds = schedule(self.graph, cfg.schedule, cfg.update.admm_activations, cfg.seed, k)
        shape = (cfg.agents, cfg.samples)
        bound = link_ratio_bound(cfg.update)  # every agent of the run has the same update config
        copies = cfg.update.other_heads is OtherHeads.COPIES
        pooled = scale_mode(cfg) is AdvScale.POOLED
        copies_bound = copies_ratio_bound(cfg.update, cfg.agents) if pooled else math.inf

        def plausible(msg: LinkMsg) -> str | None:
            return implausible_link_ratios(
                msg.r, bound, (msg.sender, copies_bound) if copies else None
            )

        for a, edges in rounds_of(rounds, self.q):
            live = [e for e in edges if learner.active(e)]  # both ends stop a link together
            if not live:
                continue
            with timed(agent, "time/admm_compute_s"):
                sent = learner.step(live)
            for edge in live:
                self.bus.put(
                    link_key(run, edge[0], edge[1], self.q),
                    LinkMsg(k, a, self.q, edge, sent[edge].numpy()).encode(),
                )
            for edge in live:
                other = other_end(edge, self.q)
                with timed(agent, "time/admm_wait_s"):
                    msg = self.wait(
                        link_key(run, edge[0], edge[1], other),
                        LinkMsg,
                        cfg.link_timeout_s,
                        f"link {edge} message of activation {a} (iteration {k})",
                        f"agent_{other}",
                        accept=plausible,
                        # any other activation, earlier or later, is a `stale` drop at once: an
                        # honest neighbour sends its later ones on this link only after this one
                        match={"iteration": k, "activation": a, "edge": edge},
                        senders={other},
                        shape={"r": shape},
                    )
                with timed(agent, "time/admm_compute_s"):
                    learner.complete(edge, torch.from_numpy(msg.r))
        agent.finish_admm(learner)

    def iteration(self, k: int) -> dict[str, float]:
        agent = self.agent
        with timed(agent, "time/rollout_s"):
            self.rollout(k)
        t0 = time.perf_counter()
        sum_squares = agent.prepare()
        agent.set_scale(self.scale(k, sum_squares))
        with timed(agent, "time/critic_s"):
            agent.fit_critic()
        with timed(agent, "time/policy_step_s"):
            if self.role.runs_admm:
                self.admm(k)
            else:
                agent.trpo_update()
        agent.stats["time/update_s"] = time.perf_counter() - t0
        metrics = agent.end_iteration()
        metrics["bus/drops"] = float(self.drops.total)
        return metrics

    def first_obs_budget_s(self, k: int) -> float:
        """How long to wait for step 0 of iteration k: step_timeout_s; at the first iteration
        this process runs, also start_timeout_s, as long as the env server may still wait
        for a late peer's token before it sends step 0 (this process waited only for its own
        peers: in the baseline modes, for the env server alone)."""
        late_peers = self.cfg.start_timeout_s if k == self.first else 0.0
        return self.cfg.step_timeout_s + late_peers

    def run(self, agent: Agent) -> None:
        self.agent = agent
        self.first = agent.iteration
        self.setup()
        metrics_path = self.out_dir / "metrics.jsonl"
        tb = (
            ScalarWriter(self.run_dir, self.name, agent.iteration) if self.cfg.tensorboard else None
        )
        try:
            with rundir.open_private(metrics_path, "a") as out:
                for k in range(agent.iteration, self.cfg.iterations):
                    metrics = self.iteration(k)
                    # the line first, then the checkpoint: a kill in between leaves a line that
                    # a resume from this checkpoint's predecessor removes, never a missing line
                    out.write(json.dumps(metrics) + "\n")
                    out.flush()
                    if tb is not None:  # before the checkpoint: a kill re-does k, never skips it
                        tb.write(k, metrics)
                    self.checkpoint()
                    self.log.info("iteration %d done: kl %.5f", k, metrics.get("trpo/kl", 0.0))
        finally:
            if tb is not None:
                tb.close()

    def checkpoint(self) -> None:
        """Save the state after this iteration (atomically) as checkpoints/iteration_<k>.pt,
        point checkpoint.pt at it, keep the last KEEP_CHECKPOINTS."""
        path = rundir.checkpoint_path(self.out_dir, self.agent.iteration)
        self.agent.save_checkpoint(path)
        rundir.fsync_dir(path.parent)
        rundir.link_latest(path, self.out_dir / rundir.LATEST)
        rundir.prune(self.out_dir)

    def report_error(self, reason: str) -> None:
        try:
            self.bus.put(
                error_key(self.cfg.run_id, self.name),
                CtlMsg.error(reason, source=self.name).encode(),
            )
        except Exception:  # the bus may already be gone; the exit code still tells
            self.log.debug("could not publish the error", exc_info=True)


def parse_args(argv: list[str] | None, with_id: bool) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    if with_id:
        p.add_argument("--id", type=int, required=True, help="agent id q (0-based)")
    p.add_argument("--config", type=Path, required=True, help="the run's config.json")
    p.add_argument("--run-dir", type=Path, required=True, help="the run directory")
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--log-level", default="INFO", help="python log level")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue from this learner's newest checkpoint")  # fmt: skip
    g.add_argument("--resume-from", type=int, default=0, metavar="K",
                   help="start at iteration K from checkpoints/iteration_K.pt (0: from scratch); "
                   "later checkpoints and metrics lines of iterations >= K are removed first "
                   "(matrpo-run --resume picks K for every process) (default: 0)")  # fmt: skip
    return p.parse_args(argv)


def serve(argv: list[str] | None, role: Mode | None) -> int:
    """Entry point shared by the agent process and the centralized learner."""
    args = parse_args(argv, with_id=role is None)
    setup_logging(args.log_level)
    try:
        cfg = RunConfig.load(args.config)
    except (OSError, ValueError, TypeError) as exc:
        logging.getLogger("agent_node").error("cannot load config %s: %s", args.config, exc)
        return ExitCode.FAILURE
    if (role is Mode.CENTRALIZED) != cfg.mode.is_central:
        logging.getLogger("agent_node").error(
            "%s: the run's mode is %s", "matrpo-central" if role else "matrpo-agent", cfg.mode
        )
        return ExitCode.USAGE
    agent_id = 0 if cfg.mode.is_central else args.id
    if not 0 <= agent_id < cfg.mode.n_learners(cfg.agents):
        logging.getLogger("agent_node").error("--id %d outside 0..%d", agent_id, cfg.agents - 1)
        return ExitCode.USAGE
    torch.set_num_threads(cfg.torch_threads)
    # a stop signal must unwind through the finally clauses so the zenoh session is closed
    on_stop_signals(exit_on_stop_signal)

    agent = make_learner(cfg, agent_id)
    name = cfg.learner_name(agent_id)
    log = logging.getLogger(f"agent_node.{name}")
    log.info("resolved config: %s", json.dumps(cfg.to_dict(), sort_keys=True))
    out_dir = args.run_dir / name
    start = args.resume_from
    if args.resume:
        done = rundir.completed(out_dir)
        start = done[-1] if done else 0
    if start < 0:
        log.error("--resume-from %d: must be >= 0", start)
        return ExitCode.USAGE
    if start > 0:
        checkpoint = rundir.checkpoint_path(out_dir, start)
        try:
            agent.load_state_dict(load_checkpoint(checkpoint))  # data only: no pickled code
        except (OSError, RuntimeError, KeyError, ValueError) as err:
            log.error("cannot resume at iteration %d from %s: %s", start, checkpoint, err)
            return ExitCode.FAILURE
        if agent.iteration != start:
            log.error("%s holds iteration %d, not %d", checkpoint, agent.iteration, start)
            return ExitCode.FAILURE
        log.info("resumed from %s at iteration %d", checkpoint, agent.iteration)
    rundir.prepare_learner_dir(out_dir, start)
    # $MATRPO_CREDENTIALS: this process's user/password for an authenticating router
    drops = DropCounter(name)
    try:
        bus = Bus.connect_process(args.connect, name, drops, retry_s=cfg.start_timeout_s)
    except ConnectError as err:
        log.error("%s", err)
        return ExitCode.FAILURE
    with bus:
        proc = AgentProcess(cfg, args.run_dir, bus, agent_id, drops=drops)
        try:
            proc.run(agent)
        except PeerFailure as err:
            log.error("%s", err)
            proc.report_error(str(err))
            return ExitCode.PEER_FAILURE
        except Exception as err:
            log.exception("%s failed", name)
            proc.report_error(f"{type(err).__name__}: {err}")
            return ExitCode.FAILURE
    log.info("%s finished %d iterations", name, cfg.iterations)
    return ExitCode.OK


def main(argv: list[str] | None = None) -> int:
    return serve(argv, role=None)


if __name__ == "__main__":
    sys.exit(main())
