"""Print the markdown table of results/README.md from experiment directories' returns.csv.

    .venv/bin/python results/ablation_table.py results/nav3_small results/nav3_ablation/*/

Per directory and learning method: the final team return (mean over the last 10% of
iterations per seed, then mean ± 95% Student-t half-width over seeds), the median over all
iterations of the end-of-ADMM consensus residual (MATRPO), and the mean exact KL per update.
"""

from __future__ import annotations

import math
import statistics
import sys
from pathlib import Path

from matrpo.experiments import final_returns, read_rows


def main(dirs: list[str]) -> None:
    print("| run | method | seeds | final team return | end-of-ADMM residual (median) | KL |")
    print("|---|---|---|---|---|---|")
    for d in dirs:
        rows = read_rows(Path(d) / "returns.csv")
        final = final_returns(rows)
        for method, (mean, half) in final.items():
            if method == "random":
                continue
            mine = [r for r in rows if r["method"] == method]
            residuals = [float(r["admm_residual"]) for r in mine if r.get("admm_residual")]
            finite = [x for x in residuals if math.isfinite(x)]
            kls = [float(r["kl"]) for r in mine if r.get("kl")]
            seeds = len({r["seed"] for r in mine})
            res = f"{statistics.median(finite):.2f}" if finite else "–"
            kl = f"{statistics.mean(kls):.4f}" if kls else "–"
            print(
                f"| {Path(d).name} | {method} | {seeds} | {mean:.1f} ± {half:.1f} | {res} | {kl} |"
            )


if __name__ == "__main__":
    main(sys.argv[1:])
