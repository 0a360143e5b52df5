"""End to end over Zenoh with real processes on 127.0.0.1: equivalence with the in-process
run, privacy of what agents publish, robustness to malformed messages, clean shutdown."""

from __future__ import annotations

import itertools
import json
import re
import threading
import time

import numpy as np
import pytest
import torch

from agent_node.inprocess import train_inprocess
from agent_node.secure_sum import MODULUS, fixed_total, from_fixed
from agent_node.steps import make_learners
from bus import (
    ActionMsg,
    Bus,
    KxMsg,
    LinkMsg,
    ObsMsg,
    ScaleMsg,
    all_keys,
    decode,
    kx_key,
    link_key,
    scale_key,
)
from run_contract.config import RunConfig
from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig
from tests.procs import free_port, stop
from topology import build, schedule

from .cluster import SMALL, launch, processes_mentioning, router, run_to_end

N = 3


def checkpoint_params(run_dir, q):
    state = torch.load(run_dir / f"agent_{q}" / "checkpoint.pt", weights_only=True)
    return torch.cat([t.reshape(-1) for t in state["policy"].values()]), state


def inprocess_params(run_dir):
    torch.set_num_threads(1)
    agents = train_inprocess(RunConfig.load(run_dir / "config.json"))
    return [a.theta for a in agents]


@pytest.mark.parametrize(("kind", "chunks"), [("cyclic", 1), ("matching", 1), ("cyclic", 2)])
def test_multiprocess_run_equals_inprocess_run(tmp_path, kind, chunks):
    """Also with the pipelined rollout: the in-process reference steps one batch."""
    run_dir = tmp_path / f"{kind}-{chunks}"
    code, out = run_to_end(
        launch(run_dir, *SMALL, "--schedule", kind, "--rollout-chunks", str(chunks))
    )
    assert code == 0, out
    assert "(authenticated, access control)" in out  # the default: docs/security.md
    reference = inprocess_params(run_dir)
    initial = make_learners(RunConfig.load(run_dir / "config.json"))
    for q in range(N):
        theta, state = checkpoint_params(run_dir, q)
        assert state["iteration"] == 2
        assert torch.allclose(theta, reference[q], atol=1e-5, rtol=0), (q, kind)
        # trained: moved away from its initial θ, by more than the agreement above
        assert (theta - initial[q].theta).abs().max() > 1e-4, q
    lines = (run_dir / "env_server" / "returns.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [0, 1]
    for q in range(N):
        metrics = [json.loads(x) for x in (run_dir / f"agent_{q}" / "metrics.jsonl").open()]
        assert len(metrics) == 2
        for key in (
            "trpo/kl",
            "admm/activations",
            "admm/residual_first",
            "admm/residual_last",
            "cg/iterations",
            "critic/loss",
            "time/rollout_s",
            "time/critic_s",
            "time/policy_step_s",
            "time/update_s",
        ):
            assert key in metrics[-1], key
        assert metrics[-1]["trpo/kl"] > 0 and metrics[-1]["admm/activations"] > 0
        # strict JSON: no NaN (a capped Gauss-Newton solve's residual is left out, not NaN)
        for line in (run_dir / f"agent_{q}" / "metrics.jsonl").open():
            json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in metrics.jsonl"))
    assert (run_dir / "learning_curve.png").stat().st_size > 0
    assert processes_mentioning(str(run_dir)) == []


@pytest.mark.parametrize(
    ("mode", "chunks"), [("independent", 1), ("centralized", 1), ("centralized", 4)]
)
def test_baseline_modes_over_processes_equal_inprocess(tmp_path, mode, chunks):
    run_dir = tmp_path / f"{mode}-{chunks}"
    code, out = run_to_end(launch(run_dir, *SMALL, "--mode", mode, "--rollout-chunks", str(chunks)))
    assert code == 0, out
    torch.set_num_threads(1)
    agents = train_inprocess(RunConfig.load(run_dir / "config.json"))
    names = ["central"] if mode == "centralized" else [f"agent_{q}" for q in range(N)]
    assert len(agents) == len(names)
    for name, agent in zip(names, agents, strict=True):
        state = torch.load(run_dir / name / "checkpoint.pt", weights_only=True)
        theta = torch.cat([t.reshape(-1) for t in state["policy"].values()])
        assert torch.allclose(theta, agent.theta, atol=1e-5, rtol=0), name
        metrics = [json.loads(x) for x in (run_dir / name / "metrics.jsonl").open()]
        assert len(metrics) == 2 and metrics[-1]["trpo/kl"] > 0
        assert "admm/activations" not in metrics[-1]
    assert processes_mentioning(str(run_dir)) == []


def test_observation_history_over_processes_equals_inprocess(tmp_path):
    """Own-observation history (policy: stack of 3, critic: diff) with episodes of 8 steps
    ending inside the 20-step iterations, over the pipelined rollout: each agent keeps every
    episode row's history across the chunks, so it acts and learns as the reference does."""
    start = tmp_path / "history.json"
    RunConfig(
        max_cycles=8,
        critic=CriticConfig(history="diff"),
        network=NetworkConfig(policy_history="stack", policy_history_frames=3),
    ).save(start)
    run_dir = tmp_path / "history"
    code, out = run_to_end(launch(run_dir, *SMALL, "--config", str(start), "--rollout-chunks", "2"))
    assert code == 0, out
    cfg = RunConfig.load(run_dir / "config.json")
    assert cfg.network.policy_history == "stack" and cfg.critic.history == "diff"
    assert cfg.max_cycles < cfg.steps and cfg.rollout_chunks == 2
    torch.set_num_threads(1)
    agents = train_inprocess(cfg)
    for q, agent in enumerate(agents):
        theta, state = checkpoint_params(run_dir, q)
        assert state["iteration"] == 2
        assert torch.allclose(theta, agent.theta, atol=1e-5, rtol=0), q
        for name, value in agent.critic.state_dict().items():
            assert torch.allclose(state["critic"][name], value, atol=1e-5, rtol=0), (q, name)
    assert processes_mentioning(str(run_dir)) == []


def test_jacobi_copies_with_link_stopping_over_processes_equals_inprocess(tmp_path):
    """Every link each round (jacobi), copies for the non-acting heads, the Gauss-Newton
    primal, the final KL line search and links that stop when converged or stalled: both ends
    of a link decide to stop from the same residuals, over the bus as in one process."""
    start = tmp_path / "jacobi.json"
    update = UpdateConfig(
        primal="gauss_newton",
        other_heads="copies",
        guard=False,
        final_line_search=True,
        # loose enough that links stop within K = 6 rounds on these few samples
        admm_tol=0.9,
        admm_patience=1,
    )
    RunConfig(schedule="jacobi", update=update).save(start)
    run_dir = tmp_path / "jacobi"
    code, out = run_to_end(launch(run_dir, *SMALL, "--config", str(start)))
    assert code == 0, out
    cfg = RunConfig.load(run_dir / "config.json")
    assert cfg.schedule == "jacobi" and cfg.update.other_heads == "copies"
    torch.set_num_threads(1)
    reference_metrics = []
    agents = train_inprocess(cfg, on_iteration=lambda r: reference_metrics.append(r.agent_metrics))
    stopped_early = False
    for q, agent in enumerate(agents):
        theta, state = checkpoint_params(run_dir, q)
        assert torch.allclose(theta, agent.theta, atol=1e-5, rtol=0), q
        metrics = [json.loads(x) for x in (run_dir / f"agent_{q}" / "metrics.jsonl").open()]
        for k, m in enumerate(metrics):
            ref = reference_metrics[k][q]
            assert m["admm/activations"] == ref["admm/activations"], (q, k)
            assert m["admm/primal_steps"] == ref["admm/primal_steps"], (q, k)
            assert m["trpo/kl"] <= cfg.update.max_kl * (1 + 1e-6)
            stopped_early |= m["admm/activations"] < 2 * cfg.update.admm_activations
    assert stopped_early  # the stopping rule was exercised
    assert processes_mentioning(str(run_dir)) == []


class Recorder:
    """A listener on the run's whole key space that also injects malformed messages."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.bus = Bus.client(endpoint, name="listener").open(retry_s=10)
        self.key_expr = all_keys(run_id)
        self.bus.subscribe(self.key_expr)
        self.samples: list[tuple[str, bytes]] = []

    def drain(self) -> None:
        while (got := self.bus.recv(self.key_expr, timeout=0)) is not None:
            self.samples.append(got)


def inprocess_sums(cfg: RunConfig) -> tuple[list[list[float]], list[bytes]]:
    """Per iteration, every agent's Σ(centred Â)² in the in-process reference run; and the
    float32 bytes of every agent's critic values V(o) and value targets of every iteration
    (the same numbers an agent process computes from the same samples)."""
    torch.set_num_threads(1)
    agents, sums, critic = make_learners(cfg), [], []
    for agent in agents:

        def prepare(original=agent.prepare, q=agent.q, agent=agent):
            value = original()
            if q == 0:
                sums.append([])
            sums[-1].append(value)
            batch = agent._batch
            with torch.no_grad():
                values = agent.critic(batch["critic_obs"])
            critic.extend(
                t.numpy().astype(np.float32).tobytes() for t in (values, batch["targets"])
            )
            return value

        agent.prepare = prepare
    train_inprocess(cfg, agents=agents)
    return sums, critic


def test_agents_publish_only_actions_link_ratios_and_masked_shares(tmp_path):
    """A listener on the whole key space sees the public keys and the masked shares: their sum
    is the total, but no share and no sum of a proper subset of shares (the old attack:
    differencing running sums) is near any agent's value or sum of values."""
    run_dir, port = tmp_path / "privacy", free_port()
    with router(port) as endpoint:
        rec = Recorder(endpoint, "privacy")
        try:
            proc = launch(run_dir, *SMALL, "--run-id", "privacy", connect=endpoint)
            code, out = run_to_end(proc)
            time.sleep(0.5)
            rec.drain()
        finally:
            rec.bus.close()
    assert code == 0, out
    cfg = RunConfig.load(run_dir / "config.json")
    by_kind: dict[str, list] = {}
    secrets: list[bytes] = []
    agent_payloads: list[bytes] = []
    for key, payload in rec.samples:
        rel = key.split("/", 2)[2]
        if rel.startswith("env/obs/"):
            msg = decode(payload, ObsMsg)
            secrets += [msg.obs.tobytes(), msg.reward.tobytes()]
        elif rel.startswith("agent/"):
            assert rel.endswith("/action"), rel
            msg = decode(payload, ActionMsg)
            assert msg.action.shape == (cfg.episodes,)
            by_kind.setdefault("action", []).append(msg)
            agent_payloads.append(payload)
        elif rel.startswith("link/"):
            msg = decode(payload, LinkMsg)
            assert msg.r.shape == (N, cfg.samples) and msg.r.dtype == np.float32
            by_kind.setdefault("link", []).append(msg)
            agent_payloads.append(payload)
        elif rel.startswith("scale/"):
            msg = decode(payload, ScaleMsg, shape={"tags": (N, 16)})
            assert rel == f"scale/{msg.sender}"
            by_kind.setdefault("scale", []).append(msg)
            agent_payloads.append(payload)
        elif rel.startswith("kx/"):
            msg = decode(payload, KxMsg)
            assert rel == f"kx/{msg.sender}" and msg.iteration == 0
            by_kind.setdefault("kx", []).append(msg)
            agent_payloads.append(payload)
        else:
            assert rel.startswith(("ctl/", "alive/")), rel
    assert len(by_kind["action"]) == 2 * cfg.steps * N
    # one message per link activation and endpoint: every agent's completed activations
    completed = sum(
        json.loads(line)["admm/activations"]
        for q in range(N)
        for line in (run_dir / f"agent_{q}" / "metrics.jsonl").open()
    )
    assert len(by_kind["link"]) == completed > 0
    # the secure sum: one public key per agent, one share per agent and iteration
    assert sorted(m.sender for m in by_kind["kx"]) == list(range(N))
    assert len(by_kind["scale"]) == cfg.iterations * N
    sums, critic_values = inprocess_sums(cfg)
    for k, values in enumerate(sums):
        shares = {m.sender: int.from_bytes(m.share.tobytes(), "little")
                  for m in by_kind["scale"] if m.iteration == k}  # fmt: skip
        assert sorted(shares) == list(range(N))
        total = sum(shares.values()) % MODULUS
        assert total == fixed_total(values)  # what is public: the in-process run's total
        for size in range(1, N):
            for subset in itertools.combinations(range(N), size):
                seen = from_fixed(sum(shares[q] for q in subset) % MODULUS)
                for guess in itertools.combinations(values, size):  # any agents' values
                    assert abs(seen - sum(guess)) > 1e-3 * sum(guess) + 1.0, (k, subset)
    # no agent payload carries private bytes: observations, rewards, critic values and value
    # targets, and the policy and critic parameters of every iteration (the initial ones, built
    # as the processes build them, and each checkpoint's: the processes keep iterations 1 and 2)
    # (the reference's numbers are the processes' own: the total of their shares above equals,
    # exactly, the fixed-point total of the reference's Σ(centred Â)², which the values enter)
    secrets += critic_values
    states = [
        {"policy": a.policy.state_dict(), "critic": a.critic.state_dict()}
        for a in make_learners(cfg)
    ]
    for q in range(N):
        saved = sorted((run_dir / f"agent_{q}" / "checkpoints").glob("iteration_*.pt"))
        assert [p.name for p in saved] == ["iteration_000001.pt", "iteration_000002.pt"]
        states += [torch.load(p, weights_only=True) for p in saved]
    for state in states:
        for tensors in (state["policy"], state["critic"]):
            for t in tensors.values():
                secrets.append(t.detach().numpy().astype(np.float32).tobytes())
    windows = {
        s[i : i + 16]
        for s in secrets
        for i in range(0, max(len(s) - 16, 1), 64)
        if len(s) >= 16 and any(s[i : i + 16])
    }
    blob = b"\0".join(agent_payloads)
    leaked = [w for w in windows if w in blob]
    assert len(windows) > 100 and leaked == []


def forged_messages(cfg: RunConfig) -> dict[str, list[bytes]]:
    """Malformed and out-of-place payloads per key pattern."""
    b, m = cfg.episodes, cfg.samples
    good_obs = ObsMsg(
        0,
        0,
        np.zeros((b, 14), np.float32),
        np.zeros(b, np.float32),
        np.zeros(b, bool),
        np.zeros(b, bool),
        np.zeros((b, 14), np.float32),
        np.full((b, N), -1),
    )
    bad_version = good_obs.to_dict() | {"v": 999}
    import msgpack  # only to forge a wrong-version message; production code never does

    base = [b"\x00garbage\xff", msgpack.packb(bad_version)]
    obs_stale = ObsMsg(
        99,
        0,
        *[
            getattr(good_obs, f)
            for f in ("obs", "reward", "terminated", "truncated", "final_obs", "last_action")
        ],
    ).encode()
    obs_shape = ObsMsg(
        0,
        0,
        np.zeros((b + 1, 14), np.float32),
        np.zeros(b + 1, np.float32),
        np.zeros(b + 1, bool),
        np.zeros(b + 1, bool),
        np.zeros((b + 1, 14), np.float32),
        np.full((b + 1, N), -1),
    ).encode()
    link_raw = LinkMsg(0, 0, 0, (0, 1), np.zeros((N, m), np.float32)).to_dict()
    nan_raw = link_raw | {"r": link_raw["r"] | {"data": np.full((N, m), np.nan, "<f4").tobytes()}}
    return {
        "obs": [*base, obs_stale, obs_shape],
        "action": [
            *base,
            ActionMsg(0, 0, 7, np.zeros(b, np.int64)).encode(),
            ActionMsg(99, 0, 0, np.zeros(b, np.int64)).encode(),
            ActionMsg(0, 0, 0, np.zeros(b + 2, np.int64)).encode(),
        ],
        "link": [
            *base,
            msgpack.packb(nan_raw),
            LinkMsg(0, 999, 0, (0, 1), np.zeros((N, m), np.float32)).encode(),
            LinkMsg(0, 0, 0, (0, 1), np.zeros((N, m + 1), np.float32)).encode(),
        ],
        "dtype": [msgpack.packb(link_raw | {"r": link_raw["r"] | {"dtype": "<f8"}})],
        "scale": [
            *base,
            ScaleMsg(99, 0, np.zeros(16, np.uint8), np.zeros((N, 16), np.uint8)).encode(),
            ScaleMsg(0, 0, np.zeros(16, np.uint8), np.zeros((N + 1, 16), np.uint8)).encode(),
            msgpack.packb(bad_version | {"kind": "scale"}),
        ],
        "kx": [
            *base,
            KxMsg(99, 0, np.zeros(32, np.uint8)).encode(),
            msgpack.packb(
                KxMsg(0, 0, np.zeros(32, np.uint8)).to_dict()
                | {"public_key": {"dtype": "|u1", "shape": [31], "data": bytes(31)}}
            ),
        ],  # fmt: skip
        "ctl": base,
    }


def implausible_messages(cfg: RunConfig) -> dict[str, list[bytes]]:
    """Well-formed messages in place (right iteration, activation, edge, sender, key) whose
    values no honest peer can send, by key: r = 1e30 and r = 10 (Σr²/M = 300, the bound is
    0.225) for every activation of every link and sender; public keys that give no usable
    secret (all zero, a point of order 8) and shares of every iteration and sender whose tags
    do not verify (the forger has no pair key). Without the checks they would be used (a share
    or key that arrived first would give a wrong total; a key, a wrong mask)."""
    n, m, run = cfg.agents, cfg.samples, cfg.run_id
    out: dict[str, list[bytes]] = {}
    for k in range(cfg.iterations):
        rounds = schedule(build(cfg.topology, n), cfg.schedule, cfg.update.admm_activations,
                          cfg.seed, k)  # fmt: skip
        for a, rnd in enumerate(rounds):
            for edge in rnd:
                for q in edge:
                    out.setdefault(link_key(run, *edge, q), []).extend(
                        LinkMsg(k, a, q, edge, np.full((n, m), v, np.float32)).encode()
                        for v in (1e30, 10.0)
                    )
        for q in range(n):
            share = np.arange(16, dtype=np.uint8)
            out.setdefault(scale_key(run, q), []).append(
                ScaleMsg(k, q, share, np.full((n, 16), 7, np.uint8)).encode()
            )
    for q in range(n):
        out.setdefault(kx_key(run, q), []).extend(
            KxMsg(0, q, np.frombuffer(key, np.uint8).copy()).encode()
            for key in (bytes(32), bytes([1]) + bytes(31))
        )
    return out


def test_malformed_messages_are_dropped_and_do_not_change_the_result(tmp_path):
    clean_dir = tmp_path / "clean"
    code, out = run_to_end(launch(clean_dir, *SMALL, "--run-id", "clean"))
    assert code == 0, out
    run_dir, port = tmp_path / "forged", free_port()
    with router(port) as endpoint:
        bus = Bus.client(endpoint, name="forger").open(retry_s=10)
        stop_flag = threading.Event()
        proc = None
        try:
            proc = launch(run_dir, *SMALL, "--run-id", "forged", connect=endpoint)
            deadline = time.monotonic() + 120
            while not (run_dir / "config.json").exists() and proc.poll() is None:
                assert time.monotonic() < deadline, "the launcher wrote no config.json"
                time.sleep(0.05)
            assert (run_dir / "config.json").exists(), f"the launcher exited {proc.returncode}"
            forged = forged_messages(RunConfig.load(run_dir / "config.json"))
            implausible = implausible_messages(RunConfig.load(run_dir / "config.json"))
            from bus import action_key, alive_key, ctl_key, error_key, obs_key

            keys = {
                "obs": [obs_key("forged", q) for q in range(N)],
                "action": [action_key("forged", q) for q in range(N)],
                "link": [
                    link_key("forged", 0, 1, 0),
                    link_key("forged", 0, 1, 1),
                    link_key("forged", 1, 2, 2),
                    link_key("forged", 0, 2, 0),
                ],
                "dtype": [link_key("forged", 0, 1, 0)],
                "scale": [scale_key("forged", q) for q in range(N)],
                "kx": [kx_key("forged", q) for q in range(N)],
                "ctl": [
                    *(error_key("forged", f"agent_{q}") for q in range(N)),
                    error_key("forged", "env"),
                    ctl_key("forged", "done"),
                ],
            }

            agents_up = [alive_key("forged", "agent", q) for q in range(N)]
            assert bus.wait_for_tokens(agents_up, timeout=120)

            def inject():
                for _ in range(600):  # bounded: at most 600 rounds, about 2 minutes
                    if stop_flag.is_set() or proc.poll() is not None:
                        return
                    for kind, payloads in forged.items():
                        for key in keys[kind]:
                            for p in payloads:
                                bus.put(key, p)
                    for key, payloads in implausible.items():
                        for p in payloads:
                            bus.put(key, p)
                    time.sleep(0.2)

            injector = threading.Thread(target=inject, daemon=True)
            injector.start()
            code, out = run_to_end(proc)
            stop_flag.set()
            injector.join(timeout=10)
        finally:
            stop_flag.set()
            if proc is not None:
                stop(proc)  # a failure above must not leave the run behind
            bus.close()
    assert code == 0, out
    for q in range(N):
        forged_theta, _ = checkpoint_params(run_dir, q)
        clean_theta, _ = checkpoint_params(clean_dir, q)
        assert torch.allclose(forged_theta, clean_theta, atol=1e-5, rtol=0), q
    drops = [
        json.loads(line)["bus/drops"]
        for q in range(N)
        for line in (run_dir / f"agent_{q}" / "metrics.jsonl").open()
    ]
    assert sum(drops) > 0
    for q in range(N):  # the implausible ones were dropped as `value`, naming the sender
        log = (run_dir / "logs" / f"agent_{q}.log").read_text()
        assert re.search(r"dropped message on '\S+/link/\S+': implausible link .* from agent_", log)
        assert "exceeds the trust-region bound" in log
        assert re.search(r"dropped message on '\S+/scale/\S+': implausible .*tag does not", log)
        assert re.search(r"dropped message on '\S+/kx/\S+': implausible .*not a usable", log)
    env_drops = json.loads((run_dir / "env_server" / "returns.jsonl").read_text().splitlines()[-1])[
        "drops"
    ]
    assert sum(env_drops.values()) > 0
