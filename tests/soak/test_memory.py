"""The soak test's memory sampling on its own (fast, in the default suite): it finds a process
tree's members by name and sees memory a child really allocates; the growth windows flag a
leak and not a flat series."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap

from tests.procs import wait_until

from .memory import MemoryMonitor, early_late_mb, process_name


def test_process_names_from_command_lines():
    py = sys.executable
    assert process_name([py, "-m", "matrpo.launcher", "--run-dir", "r"]) == "launcher"
    assert process_name([py, "-m", "bus.router", "--listen", "tcp/127.0.0.1:1"]) == "router"
    assert process_name([py, "-m", "env_server.server", "--config", "c"]) == "env_server"
    assert process_name([py, "-m", "agent_node.process", "--config", "c", "--id", "2"]) == (
        "agent_2"
    )
    assert process_name(["/usr/bin/sleep", "1"]) == "sleep"


def test_monitor_sees_a_grandchild_allocate(tmp_path):
    """A child that starts a grandchild, which touches 200 MB: the monitor of the child's tree
    finds both and reports a peak (VmHWM) above 200 MB."""
    ready = tmp_path / "ready"
    grandchild = textwrap.dedent(f"""
        import os, pathlib, time
        block = bytearray(200 * 1024 * 1024)  # zero-filled: every page is touched
        pathlib.Path({str(ready)!r}).write_text(str(os.getpid()))
        time.sleep(30)
    """)
    child = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {grandchild!r}])"
    proc = subprocess.Popen([sys.executable, "-c", child])
    try:
        monitor = MemoryMonitor(proc.pid, period=0.1, max_s=30).start()
        assert wait_until(lambda: ready.exists() and ready.read_text(), 20)
        polled = monitor.samples
        assert wait_until(lambda: monitor.samples >= polled + 3, 10)
        peaks = monitor.stop()
    finally:
        if ready.exists() and ready.read_text():
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(ready.read_text()), signal.SIGKILL)
        proc.kill()
        proc.wait(timeout=10)
    (name,) = peaks  # both are named after the interpreter
    assert peaks[name].pids == {proc.pid, int(ready.read_text())}, peaks
    assert peaks[name].hwm_kb / 1024 > 200, peaks[name].hwm_kb


def test_growth_windows_flag_a_leak_not_a_flat_series():
    flat = [(t * 0.5, 300_000 + (t % 3) * 100, t // 2) for t in range(120)]
    early, late = early_late_mb(flat)
    assert early > 290 and abs(late - early) < 1
    leak = [(t, kb + 1024 * d, d) for t, kb, d in flat]  # 1 MB more per iteration
    early, late = early_late_mb(leak)
    assert late - early > 40
