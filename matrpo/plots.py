"""Plots of a run directory (matplotlib, Agg canvas: no display needed)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

log = logging.getLogger("matrpo.plots")


def read_returns(returns_jsonl: Path) -> list[dict]:
    """The complete JSON lines of an env server's returns.jsonl (a torn last line is skipped)."""
    rows = []
    for line in Path(returns_jsonl).read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            log.warning("skipping a malformed line of %s", returns_jsonl)
    return rows


def plot_learning_curve(returns_jsonl: Path, out_png: Path, title: str = "") -> Path:
    """Write team return vs environment steps (from ``returns_jsonl``) to ``out_png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = read_returns(returns_jsonl)
    steps = [r["env_steps"] for r in rows]
    team = [r["team_return"] for r in rows]
    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(steps, team, marker="o" if len(rows) < 30 else None, label="team return")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("team return (mean over episodes)")
    ax.set_title(title or "learning curve")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    log.info("wrote %s (%d iterations)", out_png, len(rows))
    return out_png
