"""How each setting's MATRPO rows train, iteration by iteration, from the committed CSVs.

    .venv/bin/python results/fig2/dynamics.py      # writes dynamics.md here

For every finished run of a setting's MATRPO sweeps (`matrpo`: the defaults of issue 14;
`matrpo_paper`: the paper-faithful first ADMM step), from its rows in the sweep's returns.csv:
- the final return (the mean of the last 10% of iterations, as in tables.md), the best mean
  over `WINDOW` consecutive iterations and where it lies, and the mean of the last `SPAN`
  iterations: a run that rises and then falls has its best window well above its end;
- per span of `SPAN` iterations, the medians of the end-of-ADMM residual (`admm_residual`),
  the KL of the accepted step (`kl`: with the merit guard, of the agent's whole network, its
  own head and its copies of the others), the acting head's KL (`acting_kl`, the policy that
  acts), the policy step's seconds (`update_s`, one agent's share of the ring's ADMM) and the
  wall seconds per iteration (the differences of `wall_s`; medians, so a paused iteration
  does not count).
Per sweep, the run-level figures are also given as mean ± 95% Student-t half-width over its
finished seeds (no half-width below two).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from matrpo.experiments import confidence_band

HERE = Path(__file__).resolve().parent
SETTINGS = ("nav3", "nav6", "treasure8", "treasure12")
SWEEPS = {"matrpo": "MATRPO, the defaults", "matrpo_paper": "MATRPO, paper-faithful"}
WINDOW = 25
"""iterations of the moving mean whose best value is reported."""
SPAN = 100
"""iterations per span of the medians, and of the closing mean."""
FINAL_FRACTION = 0.1
"""the last share of iterations whose mean is the final return (tables.md's)."""
COLUMNS = ("admm_residual", "kl", "acting_kl", "update_s")


def finished_runs(sweep: Path) -> dict[int, list[dict]]:
    """Seed → rows (in iteration order) of every run the manifest marks done."""
    manifest = json.loads((sweep / "manifest.json").read_text())
    done = {
        int(r["seed"]): int(r["iterations"])
        for r in manifest["runs"]
        if r["method"] == "matrpo" and r["status"] == "done"
    }
    by_seed: dict[int, list[dict]] = {}
    returns = sweep / "returns.csv"
    if returns.exists():
        with returns.open() as f:
            for row in csv.DictReader(f):
                if row["method"] == "matrpo" and int(row["seed"]) in done:
                    by_seed.setdefault(int(row["seed"]), []).append(row)
    out = {}
    for seed, rows in sorted(by_seed.items()):
        rows.sort(key=lambda r: int(r["iteration"]))
        if [int(r["iteration"]) for r in rows] != list(range(done[seed])):
            raise ValueError(f"{sweep}: seed {seed} has not every iteration once in returns.csv")
        out[seed] = rows
    return out


def column(rows: Sequence[dict], name: str) -> np.ndarray:
    """A numeric column (NaN where empty: older CSVs lack the ADMM columns)."""
    return np.array([float(r[name]) if r.get(name) not in (None, "") else math.nan for r in rows])


def run_figures(rows: Sequence[dict]) -> dict:
    """Final return, best window (mean, first and last iteration) and the closing mean."""
    returns = column(rows, "team_return")
    n = len(returns)
    final = float(returns[n - max(1, round(n * FINAL_FRACTION)) :].mean())
    width = min(WINDOW, n)
    means = np.convolve(returns, np.ones(width) / width, mode="valid")
    best = int(np.argmax(means))
    return {
        "final": final,
        "best": float(means[best]),
        "best_from": best,
        "best_to": best + width - 1,
        "closing": float(returns[-min(SPAN, n) :].mean()),
    }


def nan_median(values: np.ndarray) -> float:
    """The median of the values present; NaN when there are none (no warning)."""
    present = values[~np.isnan(values)]
    return float(np.median(present)) if present.size else math.nan


def span_medians(rows: Sequence[dict]) -> list[dict]:
    """Per span of SPAN iterations: its first and last iteration and the medians of COLUMNS
    and of the wall seconds per iteration."""
    wall = column(rows, "wall_s")
    per_iteration = np.diff(np.concatenate([[0.0], wall]))
    out = []
    for start in range(0, len(rows), SPAN):
        chunk = rows[start : start + SPAN]
        medians = {name: nan_median(column(chunk, name)) for name in COLUMNS}
        medians["s_per_iteration"] = float(np.median(per_iteration[start : start + SPAN]))
        out.append({"from": start, "to": start + len(chunk) - 1, **medians})
    return out


def fmt(x: float, digits: int = 1) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def over_seeds(values: Sequence[float]) -> str:
    """mean ± 95% half-width over seeds."""
    mean, half = confidence_band(np.array(values)[:, None])
    return fmt(float(mean[0])) + (f" ± {fmt(float(half[0]))}" if len(values) > 1 else "")


def sweep_section(sweep: Path, title: str) -> list[str]:
    manifest = json.loads((sweep / "manifest.json").read_text())
    planned = sum(1 for r in manifest["runs"] if r["method"] == "matrpo")
    runs = finished_runs(sweep)
    lines = [f"### {title} (`{sweep.name}`): {len(runs)} of {planned} seeds finished", ""]
    if not runs:
        return lines + ["No run finished yet."]
    figures = {seed: run_figures(rows) for seed, rows in runs.items()}
    lines += [
        f"| seed | final | best {WINDOW}-iteration mean (iterations) | last {SPAN} |",
        "|---|---|---|---|",
    ]
    for seed, f in figures.items():
        lines.append(
            f"| {seed} | {fmt(f['final'])} | {fmt(f['best'])} ({f['best_from']}–{f['best_to']})"
            f" | {fmt(f['closing'])} |"
        )
    lines.append(
        "| over seeds | "
        + " | ".join(over_seeds([f[k] for f in figures.values()]) for k in ("final", "best"))
        + f" | {over_seeds([f['closing'] for f in figures.values()])} |"
    )
    lines += [
        "",
        "| seed | iterations | residual | kl | acting kl | update s | s/iteration |",
        "|---|---|---|---|---|---|---|",
    ]
    for seed, rows in runs.items():
        for s in span_medians(rows):
            lines.append(
                f"| {seed} | {s['from']}–{s['to']} | {fmt(s['admm_residual'], 2)}"
                f" | {fmt(s['kl'], 4)} | {fmt(s['acting_kl'], 4)} | {fmt(s['update_s'], 2)}"
                f" | {fmt(s['s_per_iteration'], 1)} |"
            )
    return lines


def render(root: Path) -> str:
    text = [
        "# Training dynamics of the MATRPO rows (generated by `results/fig2/dynamics.py`;"
        " do not edit)",
        "",
        f"Finished runs only. Final: the mean of the last {FINAL_FRACTION:.0%} of iterations;"
        f" best: the highest mean over {WINDOW} consecutive iterations; last {SPAN}: the mean"
        f" of the last {SPAN}. Medians per span of {SPAN} iterations: residual (end of ADMM),"
        " kl (the accepted step's; with the guard, of the whole network), acting kl (the"
        " acting head's), update s (the policy step), s/iteration (wall).",
    ]
    for setting in SETTINGS:
        sweeps = [root / setting / name for name in SWEEPS if (root / setting / name).is_dir()]
        if not sweeps:
            continue
        text += ["", f"## {setting}"]
        for sweep in sweeps:
            text += [""] + sweep_section(sweep, SWEEPS[sweep.name])
    return "\n".join(text) + "\n"


def main() -> None:
    text = render(HERE)
    (HERE / "dynamics.md").write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
