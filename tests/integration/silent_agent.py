"""Test helper process: the real agent process, except that agent ``$SILENT_AGENT`` hangs in
its first ADMM phase without sending a link message. It stays alive (its liveliness token stays
up) and acted in the rollout, so its neighbours see a live but silent peer. It leaves the hang
only on another process's ``ctl/error`` (or a signal), and after 120 s at most.

Run through the launcher with ``MATRPO_AGENT_MODULE=<this file>`` (every agent runs it; only
the one whose ``--id`` equals ``SILENT_AGENT`` is silent).
"""

from __future__ import annotations

import os
import sys
import time

from agent_node import process


def hang(self: process.AgentProcess, k: int) -> None:
    for _ in range(1200):  # bounded: 120 s
        self.check()  # raises PeerFailure once a neighbour has reported its timeout
        time.sleep(0.1)


def main(argv: list[str]) -> int:
    q = int(argv[argv.index("--id") + 1])
    if q == int(os.environ.get("SILENT_AGENT", "-1")):
        process.AgentProcess.admm = hang  # type: ignore[method-assign]
    return process.main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
