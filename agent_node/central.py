"""The centralized TRPO baseline learner as a process: one policy over the joint action from all
observations and the team reward (`matrpo-central`; CLI as `agent_node.process` without --id)."""

from __future__ import annotations

import sys

from agent_node.process import serve
from run_contract.roles import Mode


def main(argv: list[str] | None = None) -> int:
    return serve(argv, role=Mode.CENTRALIZED)


if __name__ == "__main__":
    sys.exit(main())
