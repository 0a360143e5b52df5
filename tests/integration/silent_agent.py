"""Test helper process: the real agent process, except that agent ``$SILENT_AGENT`` never sends
its ADMM link messages. It stays alive (its liveliness token stays up), acts in every rollout
step and reads its neighbours' links, so its neighbours see a live but silent peer.

Run through the launcher with ``MATRPO_AGENT_MODULE=<this file>`` (every agent runs it; only
the one whose ``--id`` equals ``SILENT_AGENT`` is silent).
"""

from __future__ import annotations

import os
import sys

from agent_node import process


def main(argv: list[str]) -> int:
    q = int(argv[argv.index("--id") + 1])
    if q == int(os.environ.get("SILENT_AGENT", "-1")):
        put = process.Bus.put

        def silent_put(self: process.Bus, key: str, payload: bytes) -> None:
            if "/link/" not in key:  # swallow only the link messages
                put(self, key, payload)

        process.Bus.put = silent_put  # type: ignore[method-assign]
    return process.main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
