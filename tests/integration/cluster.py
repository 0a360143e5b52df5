"""Real multi-process runs for the integration tests: a test-owned router, the launcher, and a
listener session on the run's whole key space. Every wait is bounded; every process is killed
in `finally`."""

from __future__ import annotations

import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from tests.procs import leftovers, port_open, stop, wait_until

PY = sys.executable
RUN_TIMEOUT_S = 240.0


@contextmanager
def router(port: int):
    """A standalone Python Zenoh router on 127.0.0.1:port for the duration of the block."""
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [PY, "-m", "bus.router", "--listen", endpoint],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        if not wait_until(lambda: port_open(port), 20):
            raise RuntimeError("router did not start")
        yield endpoint
    finally:
        stop(proc)


def launch(run_dir: Path, *args: str, connect: str | None = None) -> subprocess.Popen:
    cmd = [PY, "-m", "matrpo.launcher", "--run-dir", str(run_dir), "--no-progress", *args]
    if connect:
        cmd += ["--connect", connect]
    return subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def run_to_end(proc: subprocess.Popen, timeout: float = RUN_TIMEOUT_S) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        stop(proc)
        out, _ = proc.communicate()
        raise AssertionError(f"run did not finish within {timeout} s:\n{out}") from None
    finally:
        stop(proc)
    return proc.returncode, out


def processes_mentioning(text: str) -> list[int]:
    """PIDs of live processes whose command line contains `text` (e.g. a run directory)."""
    return [pid for pid, _ in leftovers(text)]


SMALL = [
    "--task",
    "navigation",
    "--agents",
    "3",
    "--iterations",
    "2",
    "--episodes",
    "4",
    "--steps",
    "20",
    "--admm-activations",
    "6",
    "--seed",
    "3",
]
