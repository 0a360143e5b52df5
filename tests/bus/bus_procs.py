"""Helpers for tests with real processes on 127.0.0.1: free ports, router and client processes."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from tests.procs import free_port, port_open, wait_until

HERE = Path(__file__).resolve().parent
SRC = HERE.parents[1]  # the repository root: the packages live there


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(SRC), env.get("PYTHONPATH", "")]))
    return env


def spawn(*args: str) -> subprocess.Popen:
    """Start ``python args...`` with the project's src on the path; output captured."""
    return subprocess.Popen(
        [sys.executable, *args],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def kill(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    """Make sure ``proc`` is gone (idempotent)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def start_router(port: int, *args: str, timeout: float = 10.0) -> subprocess.Popen:
    """Start ``python -m bus.router`` on 127.0.0.1:port (more router flags in ``args``, e.g.
    ``--access FILE``) and wait until it accepts connections."""
    proc = spawn("-m", "bus.router", "--listen", f"tcp/127.0.0.1:{port}", *args)
    if not wait_until(lambda: port_open(port) or proc.poll() is not None, timeout):
        kill(proc)
        raise RuntimeError(f"router on port {port} did not come up in {timeout} s")
    if proc.poll() is not None:
        _, err = proc.communicate(timeout=5)
        raise RuntimeError(f"router exited with {proc.returncode}: {err}")
    return proc


@contextlib.contextmanager
def router_process() -> Iterator[tuple[subprocess.Popen, str]]:
    """A router subprocess on a free port, always killed afterwards."""
    port = free_port()
    proc = start_router(port)
    try:
        yield proc, f"tcp/127.0.0.1:{port}"
    finally:
        kill(proc)
