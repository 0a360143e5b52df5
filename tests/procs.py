"""Shared helpers for tests that run real processes on 127.0.0.1: free ports, bounded waits,
stopping a process group, and finding processes left behind. Imported as `tests.procs`
(pytest puts the repository root on sys.path, see `pythonpath` in pyproject.toml)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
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


def deliver(tx, key: str, rx, sub: str | None = None, n: int = 5, first_s: float = 5.0) -> None:
    """Put on ``key`` from bus ``tx`` until bus ``rx`` (subscribed to ``sub``, default ``key``)
    receives, drain the probes, then put ``n`` more, all of which ``rx`` must receive (bounded
    waits); then wait a little so that messages a test expects to be denied could arrive."""
    sub = sub or key
    deadline = time.monotonic() + first_s
    while rx.recv(sub, timeout=0.05) is None:
        assert time.monotonic() < deadline, f"positive control got nothing on {sub}"
        tx.put(key, b"probe")
    time.sleep(0.2)
    while rx.recv(sub, timeout=0) is not None:  # probes in flight
        pass
    for i in range(n):
        tx.put(key, b"msg%d" % i)
    assert wait_until(lambda: rx.pending(sub) >= n, 5), rx.pending(sub)
    time.sleep(0.3)


def stop(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGTERM the process group of ``proc`` (started with ``start_new_session=True``), SIGKILL
    after ``grace_s``; reap it, then SIGKILL anything the leader left behind in its group."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            continue
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
