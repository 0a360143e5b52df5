"""Peak memory of a process tree, from /proc (Linux): every ``period`` seconds, every live
descendant of a root pid (and the root) is read: ``VmHWM`` (the kernel's peak resident set
of that process so far) and ``VmRSS`` (resident now), keyed by a process name derived from its
command line. Bounded in samples and stopped explicitly."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

NAMES = {
    "matrpo.launcher": "launcher",
    "bus.router": "router",
    "env_server.server": "env_server",
    "tests.soak.forger": "forger",
}


def process_name(argv: list[str]) -> str:
    """``launcher``, ``router``, ``env_server``, ``agent_<q>`` or the program's name."""
    for module, name in NAMES.items():
        if module in argv:
            return name
    if "agent_node.process" in argv and "--id" in argv:
        return f"agent_{argv[argv.index('--id') + 1]}"
    return Path(argv[0]).name if argv else "?"


def _status_kb(pid: int) -> tuple[int, int] | None:
    """(VmHWM, VmRSS) in kB, or None if the process is gone (or a zombie)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    values = {}
    for line in text.splitlines():
        if line.startswith(("VmHWM:", "VmRSS:")):
            name, kb = line.split(":", 1)
            values[name] = int(kb.split()[0])
    if len(values) < 2:
        return None
    return values["VmHWM"], values["VmRSS"]


def _children_map() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(entry.name))
    return kids


def descendants(root: int) -> list[int]:
    """``root`` and every live descendant of it."""
    kids, out, todo = _children_map(), [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(kids.get(pid, []))
    return out


@dataclass
class Peak:
    """What was seen of one named process in one part of the run."""

    hwm_kb: int = 0
    rss_kb: int = 0
    pids: set[int] = field(default_factory=set)
    rss_series: list[tuple[float, int, int]] = field(default_factory=list)
    """(seconds since monitoring started, VmRSS kB, iterations done) at each poll."""


class MemoryMonitor:
    """Polls the tree under ``root`` (plus ``extra`` pids) in a thread until :meth:`stop`."""

    def __init__(
        self,
        root: int,
        progress: Callable[[], int] = lambda: 0,
        period: float = 0.5,
        max_s: float = 900,
    ) -> None:
        self.root, self.progress, self.period = root, progress, period
        self.extra: tuple[int, ...] = ()
        """more pids to sample (not descendants of root)."""
        self.max_samples = int(max_s / period)
        self.peaks: dict[str, Peak] = {}
        self.samples = 0
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="memory-monitor", daemon=True)

    def start(self) -> MemoryMonitor:
        self._thread.start()
        return self

    def stop(self) -> dict[str, Peak]:
        self._stop.set()
        self._thread.join(timeout=10)
        return self.peaks

    def poll(self) -> None:
        now = time.monotonic() - self._t0
        done = self.progress()
        for pid in {*descendants(self.root), *self.extra}:
            got = _status_kb(pid)
            if got is None:
                continue
            try:
                raw = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            name = process_name([a.decode(errors="replace") for a in raw.split(b"\0") if a])
            peak = self.peaks.setdefault(name, Peak())
            peak.hwm_kb = max(peak.hwm_kb, got[0])
            peak.rss_kb = max(peak.rss_kb, got[1])
            peak.pids.add(pid)
            peak.rss_series.append((now, got[1], done))
        self.samples += 1

    def _run(self) -> None:
        while not self._stop.is_set() and self.samples < self.max_samples:
            self.poll()
            self._stop.wait(self.period)


def early_late_mb(series: list[tuple[float, int, int]], span: int = 5) -> tuple[float, float]:
    """Max VmRSS (MB) while iterations first+3 .. first+3+span were running, and while the last
    `span` were (first, last: the iteration counts seen in `series`); (0, 0) if either window
    has no sample. Start-up (imports, loading) is before the first window, so a process that
    leaks a little every iteration shows a larger second figure."""
    done = [d for _, _, d in series]
    if not done:
        return 0.0, 0.0
    first, last = min(done), max(done)
    early = [kb for _, kb, d in series if first + 3 <= d < first + 3 + span]
    late = [kb for _, kb, d in series if last - span <= d < last]
    return max(early, default=0) / 1024, max(late, default=0) / 1024


ORDER = ["launcher", "router", "env_server", "agent_0", "agent_1", "agent_2", "forger"]


def as_json(parts: dict[str, dict[str, Peak]]) -> dict:
    """{part: {name: {"peak_mb", "max_rss_mb", "pids"}}} for a JSON file."""
    return {
        part: {
            name: {
                "peak_mb": round(p.hwm_kb / 1024, 1),
                "max_rss_mb": round(p.rss_kb / 1024, 1),
                "pids": sorted(p.pids),
                "rss_early_late_mb": [round(x, 1) for x in early_late_mb(p.rss_series)],
                "rss_series_mb": [  # (s, MB, iterations done), at most ~60 points
                    (round(t, 1), round(kb / 1024, 1), d)
                    for t, kb, d in p.rss_series[:: max(1, len(p.rss_series) // 60)]
                ],
            }
            for name, p in peaks.items()
        }
        for part, peaks in parts.items()
    }


def format_table(report: dict) -> str:
    """A Markdown table: one row per process, peak MB (VmHWM) per part of the run."""
    parts = list(report)
    names = sorted({n for part in parts for n in report[part]},
                   key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))  # fmt: skip
    last = parts[-1]
    head = "| process | " + " | ".join(f"peak MB, {p}" for p in parts)
    head += f" | RSS MB, {last}: iterations 3-8 -> last 5 |"
    rows = [head, "|---|" + "---|" * (len(parts) + 1)]
    for n in names:
        cells = [f"{report[p][n]['peak_mb']:.0f}" if n in report[p] else "-" for p in parts]
        trend = report[last].get(n, {}).get("rss_early_late_mb") or []
        cells.append(" -> ".join(f"{x:.0f}" for x in trend) or "-")
        rows.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
