"""Process plumbing that every process of a run shares: logging set-up, stop signals, the
exit codes the launcher, docker-compose and a user's scripts read, and the description of the
machine that results record.

Exit codes (every process; docs/protocol.md):

* 0 (:attr:`ExitCode.OK`): the work is done;
* 1 (:attr:`ExitCode.FAILURE`): this process failed (a config it cannot load, an error);
* 2 (:attr:`ExitCode.USAGE`): bad command-line arguments (argparse's own code);
* 3 (:attr:`ExitCode.PEER_FAILURE`): a peer died, reported an error, or stayed silent past
  its timeout, so the run cannot go on (the same cause gives the same code in the env server
  and in a learner);
* 128 + N: stopped by signal N (SIGTERM, SIGINT), after closing the bus session.

The router is the exception, as zenohd is: it serves until a stop signal and then exits 0.
"""

from __future__ import annotations

import logging
import os
import platform
import signal
import threading
from collections.abc import Callable
from enum import IntEnum
from pathlib import Path
from types import FrameType
from typing import Any

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
"""the format of every process's log lines (and of <run-dir>/logs/<process>.log)."""
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
"""the signals that ask a process to stop cleanly."""

SignalHandler = Callable[[int, FrameType | None], Any]


class ExitCode(IntEnum):
    """The exit codes of every process of a run (see the module docstring)."""

    OK = 0
    FAILURE = 1
    USAGE = 2
    PEER_FAILURE = 3


REASON_LIMIT = 200
"""characters of a peer's error reason that reach a log line (the rest is cut and counted)."""


def log_safe(text: object, limit: int = REASON_LIMIT) -> str:
    """``text`` as one printable log line of at most about ``limit`` characters: control
    characters (newlines, escapes) shown escaped, so a peer's words can never forge a line."""
    value = str(text)
    shown = "".join(c if c.isprintable() else repr(c)[1:-1] for c in value[:limit])
    return shown if len(value) <= limit else f"{shown}... [{len(value) - limit} more characters]"


def signal_exit_code(signum: int) -> int:
    """The exit code of a process stopped by signal ``signum``: 128 + signum."""
    return 128 + signum


def setup_logging(level: str) -> None:
    """Log lines of ``level`` and above to stderr in :data:`LOG_FORMAT` (the launcher sends each
    child's stderr to <run-dir>/logs/<process>.log)."""
    logging.basicConfig(level=level.upper(), format=LOG_FORMAT)


def on_stop_signals(handler: SignalHandler) -> dict[int, Any]:
    """Install ``handler`` for every stop signal; the handlers it replaced, by signal."""
    return {s: signal.signal(s, handler) for s in STOP_SIGNALS}


def exit_on_stop_signal(signum: int, _frame: FrameType | None) -> None:
    """A stop-signal handler that unwinds the main thread with SystemExit(128 + signum), so
    ``finally`` clauses and ``with`` blocks (the bus session) still run."""
    raise SystemExit(signal_exit_code(signum))


class StopFlag:
    """A stop-signal handler for loops that poll: remembers that, and which, signal came."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum = 0

    def set(self, signum: int = 0) -> None:
        """Raise the flag (``signum`` 0: not for a signal, e.g. a worker thread failed)."""
        self.signum = signum
        self.event.set()

    def __call__(self, signum: int, _frame: FrameType | None) -> None:
        self.set(signum)

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self.event.wait(timeout)


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name: Linux's `cpuinfo` "model name" (`platform.processor()` is empty
    there), else `platform.processor()`, else the architecture."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def machine(*extra: str) -> str:
    """This machine as results record it: CPU model and architecture, core count, Python,
    then `extra` (e.g. "torch 2.13.0"); e.g. "AMD EPYC (x86_64), 2 cores, Python 3.11.7"."""
    model, arch = cpu_model(), platform.machine()
    cpu = model if not arch or arch in model else f"{model} ({arch})"
    return ", ".join(
        [cpu, f"{os.cpu_count()} cores", f"Python {platform.python_version()}", *extra]
    )
