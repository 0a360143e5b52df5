"""Shared helpers for tests that run real processes on 127.0.0.1: free ports, bounded waits,
and finding processes left behind. Imported as `tests.procs` (pytest puts the repository root
on sys.path, see `pythonpath` in pyproject.toml)."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_open(port: int) -> bool:
    """True if something accepts TCP connections on 127.0.0.1:port."""
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


def wait_until(pred: Callable[[], bool], timeout: float, poll: float = 0.02) -> bool:
    """Poll ``pred`` until it is true or ``timeout`` seconds pass (bounded)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


def leftovers(marker: str) -> list[tuple[int, str]]:
    """(pid, cmdline) of live processes whose command line mentions ``marker``."""
    found = []
    me = os.getpid()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            raw = (entry / "cmdline").read_bytes()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        cmd = raw.replace(b"\0", b" ").decode(errors="replace")
        if marker in cmd and state != "Z":
            found.append((int(entry.name), cmd))
    return found
