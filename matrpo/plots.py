"""Plots of a run directory (matplotlib, Agg canvas: no display needed)."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

log = logging.getLogger("matrpo.plots")

RESIDUAL = "admm/residual_last"
KL = "trpo/kl"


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


def plot_learning_curve(
    returns_jsonl: Path,
    out_png: Path,
    title: str = "",
    random_returns: Sequence[float] | None = None,
    metrics: Mapping[str, Sequence[dict]] | None = None,
    max_kl: float | None = None,
) -> Path:
    """Write the run's plot to ``out_png``: team return vs environment steps (from
    ``returns_jsonl``) with the random policy's per-iteration return as a dashed reference,
    and, from each learner's ``metrics`` (name → its metrics.jsonl rows), one panel of the
    end-of-ADMM residual (``admm/residual_last``) and one of the KL (``trpo/kl``) per learner,
    in multiples of ``max_kl`` when given. A panel without data is left out."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = read_returns(returns_jsonl)
    steps = [r["env_steps"] for r in rows]
    per_iteration = rows[1]["env_steps"] - rows[0]["env_steps"] if len(rows) > 1 else 1
    metrics = metrics or {}
    panels = [("team", None)]
    for key in (RESIDUAL, KL):
        if any(any(key in m for m in ms) for ms in metrics.values()):
            panels.append(("metric", key))
    fig = Figure(figsize=(6.5, 3.2 * len(panels) + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    marker = "o" if len(rows) < 30 else None
    ax = axes[0]
    ax.plot(steps, [r["team_return"] for r in rows], marker=marker, label="team return")
    if random_returns:
        n = len(random_returns)
        ax.plot(
            [per_iteration * (k + 1) for k in range(n)],
            random_returns,
            color="grey",
            linestyle="--",
            label=f"random policy (mean {sum(random_returns) / n:.1f})",
        )
    ax.set_ylabel("team return (mean over episodes)")
    ax.set_title(title or "learning curve")
    for ax, (_, key) in zip(axes[1:], panels[1:], strict=True):
        scale = max_kl if key == KL and max_kl else 1.0
        for name, ms in metrics.items():
            points = [(m["iteration"], m[key]) for m in ms if key in m]
            if points:
                ax.plot(
                    [per_iteration * (k + 1) for k, _ in points],
                    [v / scale for _, v in points],
                    marker=marker,
                    label=name,
                )
        if key == RESIDUAL:
            ax.set_ylabel("end-of-ADMM residual")
            ax.set_yscale("log")
        else:
            ax.set_ylabel("KL / (δ/N)" if scale != 1.0 else "KL")
            if scale != 1.0:
                ax.axhline(1.0, color="grey", linestyle=":", label="δ/N")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("environment steps")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    log.info("wrote %s (%d iterations)", out_png, len(rows))
    return out_png
