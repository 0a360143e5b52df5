"""The variant table of results/admm_variants/README.md, recomputed from the sweeps' returns.csv.

    .venv/bin/python results/admm_variants/table.py            # every sweep in this folder

Per sweep and learning method: seeds; the final team return (mean over the last 10% of
iterations per seed, then mean ± 95% Student-t half-width over seeds); the share of the
random → centralized gap it closes (both from the `today` sweep, the same seeds); the
end-of-ADMM residual (mean over seeds) at iterations 0, 9, 29 and 59 and over the last 10%;
the acting head's exact KL (`acting_kl`) and the whole update's (`kl`) in multiples of δ/N,
mean over iterations and seeds; and the mean seconds per iteration of the policy update
(`update_s`: an agent's share of the ADMM, without the critic fit) and of the whole
iteration (from `wall_s`), each run on one torch thread, two runs at a time on the 2-core
machine.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from pathlib import Path

from matrpo.experiments import final_returns, read_rows

HERE = Path(__file__).resolve().parent
CURVE_AT = (0, 9, 29, 59)
MAX_KL = 0.003  # δ/N of Table I for navigation N = 3, which every sweep here uses


def mean_of(rows: list[dict], field: str, iteration: int | None = None) -> float:
    values = [
        float(r[field])
        for r in rows
        if r.get(field) not in (None, "")
        and (iteration is None or int(r["iteration"]) == iteration)
        and math.isfinite(float(r[field]))
    ]
    return statistics.mean(values) if values else math.nan


def seconds_per_iteration(rows: list[dict]) -> float:
    """Mean over seeds of the run's wall time over its iterations (wall_s is cumulative)."""
    per_seed = []
    for seed in sorted({r["seed"] for r in rows}):
        mine = sorted((r for r in rows if r["seed"] == seed), key=lambda r: int(r["iteration"]))
        per_seed.append(float(mine[-1]["wall_s"]) / len(mine))
    return statistics.mean(per_seed)


def fmt(x: float, digits: int = 2) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def main(dirs: list[Path]) -> None:
    today = read_rows(HERE / "today" / "returns.csv") if (HERE / "today").exists() else []
    ref = final_returns(today) if today else {}
    random_mean = ref.get("random", (math.nan,))[0]
    central_mean = ref.get("centralized", (math.nan,))[0]
    print(
        "| sweep | method | seeds | final team return | gap closed | residual @"
        + " / ".join(str(i + 1) for i in CURVE_AT)
        + " | residual, last 10% | acting KL / (δ/N) | KL / (δ/N) | update s / it | s / it |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for d in dirs:
        rows = read_rows(d / "returns.csv")
        manifest = json.loads((d / "manifest.json").read_text())
        wanted = {run["method"] for run in manifest["runs"]}
        done = {run["name"] for run in manifest["runs"] if run["status"] == "done"}
        for method, (mean, half) in final_returns(rows).items():
            if method == "random":
                continue
            mine = [r for r in rows if r["method"] == method]
            seeds = len({r["seed"] for r in mine})
            total = sum(1 for run in manifest["runs"] if run["method"] == method)
            gap = (mean - random_mean) / (central_mean - random_mean)
            n_iter = max(int(r["iteration"]) for r in mine) + 1
            last = [r for r in mine if int(r["iteration"]) >= n_iter - max(1, round(n_iter / 10))]
            curve = " / ".join(fmt(mean_of(mine, "admm_residual", i)) for i in CURVE_AT)
            print(
                f"| {d.name} | {method} | {seeds}/{total} | {mean:.1f} ± {half:.1f} | "
                f"{fmt(100 * gap, 0)}% | {curve} | {fmt(mean_of(last, 'admm_residual'))} | "
                f"{fmt(mean_of(mine, 'acting_kl') / MAX_KL)} | "
                f"{fmt(mean_of(mine, 'kl') / MAX_KL)} | "
                f"{fmt(mean_of(mine, 'update_s'))} | {fmt(seconds_per_iteration(mine))} |"
            )
        missing = wanted - {r["method"] for r in rows} - {"random"}
        if missing or len(done) < len(manifest["runs"]):
            print(f"| {d.name} | (unfinished: {len(done)}/{len(manifest['runs'])} runs done) |")


if __name__ == "__main__":
    args = [Path(a) for a in sys.argv[1:]]
    main(args or sorted(p.parent for p in HERE.glob("*/manifest.json")))
