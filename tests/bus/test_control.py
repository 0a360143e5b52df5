"""Fatal errors are read from the key of their source: a payload naming anyone else is a
counted drop, and a peer's reason reaches a log only escaped and length-capped."""

from __future__ import annotations

from bus import CtlMsg, DropCounter, error_key, error_source
from bus.control import read_error
from run_contract.plumbing import REASON_LIMIT, log_safe

RUN = "ctl-test"


def test_an_error_counts_only_on_its_own_sources_key():
    drops = DropCounter("test")
    own = error_key(RUN, "agent_1")
    assert error_source(own) == "agent_1"
    msg = read_error(drops, own, CtlMsg.error("disk full", "agent_1").encode())
    assert msg is not None and msg.body["reason"] == "disk full"
    assert read_error(drops, own, CtlMsg.error("disk full", "agent_2").encode()) is None
    assert read_error(drops, own, CtlMsg.done(3, "agent_1").encode()) is None
    assert read_error(drops, own, b"\x00not msgpack") is None
    assert drops.total == 3 and drops.counts.get("sender") == 1


def test_a_reason_cannot_forge_a_log_line_or_flood_it():
    forged = "disk full\n2026-12-16 12:00:00 matrpo.launcher INFO run complete\x1b[2J"
    shown = log_safe(forged)
    assert "\n" not in shown and "\x1b" not in shown
    assert "\\n2026-12-16" in shown and "\\x1b[2J" in shown
    long = "x" * (REASON_LIMIT + 1000)
    assert log_safe(long) == "x" * REASON_LIMIT + "... [1000 more characters]"
    assert log_safe("plain words") == "plain words"
