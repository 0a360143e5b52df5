"""The env server's collection of chunked actions (RunConfig.rollout_chunks), without a network:
a stand-in bus hands `EnvServer.collect` action messages in a chosen order."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from bus import ActionMsg, Bus, action_key
from env_server.server import EnvServer, RunFailure
from run_contract.config import RunConfig
from run_contract.plumbing import StopFlag

B, C, N = 4, 2, 3


class ScriptedBus:
    """Only what `collect` uses: `recv` pops the scripted actions, nothing else arrives."""

    def __init__(self, action_sub: str) -> None:
        self.action_sub = action_sub
        self.script: deque[tuple[str, bytes]] = deque()

    def send(self, cfg: RunConfig, sender: int, step: int, chunk: int, key_of: int | None = None):
        action = np.full(B // C, 10 * step + chunk + sender % 5, dtype=np.int64) % 5
        msg = ActionMsg(0, step, sender, action, chunk=chunk)
        key = action_key(cfg.run_id, sender if key_of is None else key_of)
        self.script.append((key, msg.encode()))
        return action

    def recv(self, key: str, timeout: float | None = None):
        if key == self.action_sub and self.script:
            return self.script.popleft()
        return None

    messages = Bus.messages  # the real wait loop, over the scripted recv


@pytest.fixture
def server(tmp_path):
    cfg = RunConfig(run_id="chunks", episodes=B, steps=3, rollout_chunks=C, seed=1)
    srv = EnvServer(cfg, tmp_path, None, StopFlag())
    srv.bus = ScriptedBus(srv.action_sub)
    return cfg, srv


def test_actions_for_a_later_chunk_wait_and_stale_ones_are_dropped(server):
    cfg, srv = server
    bus = srv.bus
    early = bus.send(cfg, 0, 0, 1)  # agent 0 already answers chunk 1
    first = [bus.send(cfg, q, 0, 0) for q in (0, 1)]
    bus.send(cfg, 2, 1, 0)  # two positions ahead: the env never published it
    bus.send(cfg, 0, 0, 1)  # a duplicate of the waiting one
    bus.send(cfg, 0, 0, 5)  # no such chunk
    first.append(bus.send(cfg, 2, 0, 0))
    got = srv.collect(0, 0, 5.0, c=0)
    np.testing.assert_array_equal(got, np.stack(first, axis=1))
    assert srv.drops.counts == {"stale": 2, "value": 1}
    second = [early, bus.send(cfg, 1, 0, 1)]
    bus.send(cfg, 2, 0, 0)  # chunk 0 is done: behind
    second.append(bus.send(cfg, 2, 0, 1))
    got = srv.collect(0, 0, 5.0, c=1)
    np.testing.assert_array_equal(got, np.stack(second, axis=1))
    assert srv.drops.counts == {"stale": 3, "value": 1}
    assert srv._early == {}


def test_the_window_and_the_sender_key_are_checked(server):
    cfg, srv = server
    bus = srv.bus
    bus.send(cfg, 1, 0, 0, key_of=0)  # agent 1's action on agent 0's key
    bus.send(cfg, 0, cfg.steps, 0)  # a step beyond T
    with pytest.raises(RunFailure, match="no action from agent_0, agent_1, agent_2 .* chunk 0"):
        srv.collect(0, 0, 0.3, c=0)
    assert srv.drops.counts == {"sender": 1, "stale": 1}


def test_episodes_must_split_into_equal_chunks():
    with pytest.raises(ValueError, match="multiple of rollout_chunks"):
        RunConfig(episodes=5, rollout_chunks=2)
    with pytest.raises(ValueError, match="rollout_chunks must be >= 1"):
        RunConfig(rollout_chunks=0)
    assert RunConfig(episodes=6, rollout_chunks=3).chunk_episodes == 2
