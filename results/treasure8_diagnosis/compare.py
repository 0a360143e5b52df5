"""Treasure collection N = 8 at the first 100 iterations: the diagnostic rows of this folder
against the same seeds' Fig. 2 runs, cut to the same iterations.

    .venv/bin/python results/treasure8_diagnosis/compare.py   # prints the table, writes compare.png

Every row is a sweep of the Fig. 2 setting (6 hunters + 2 banks, 10k steps per iteration,
seeds 0-4, Table I's delta/N, K and beta); each run is cut to its first `ITERATIONS`
iterations, so a 500-iteration Fig. 2 run and a 100-iteration run here are compared over the
same iterations. Final return: per seed the mean of the last 10% of those iterations, then
mean +- 95% Student-t half-width over seeds; the Welch 95% intervals of each row minus MATRPO
and minus centralized TRPO, and of each step of CHAIN (one change at a time).
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "fig2"))
import fig2  # noqa: E402  (results/fig2/fig2.py: the tables' statistics)

from matrpo.experiments import plot_methods  # noqa: E402

ITERATIONS = 100
"""the iterations every run is cut to: the diagnostic sweeps' length."""
FOLDERS = [HERE.parent / "fig2" / "treasure8", HERE]
CHAIN = ["matrpo", "team_advantage", "one_region", "agent_critics", "centralized"]
"""from MATRPO to centralized TRPO one change at a time: consensus → the shared advantage
stepped by each agent under its own bound → the agents' policies under one bound → one
network on every observation under that bound → its own critic's advantages."""


def cut_rows() -> list[dict]:
    """Every finished run's first ITERATIONS rows, labelled as in fig2.py (this folder's by
    their method); runs shorter than that are left out. The random policy is deterministic per
    seed, so this folder's random rows must equal Fig. 2's: checked, then kept once."""
    fig2_rows, _ = fig2.read_setting(FOLDERS[0])
    here_rows, _ = fig2.read_setting(HERE)
    fig2_rows = [r for r in fig2_rows if int(r["iteration"]) < ITERATIONS]
    here_rows = [r for r in here_rows if int(r["iteration"]) < ITERATIONS]

    def random_of(rows: list[dict]) -> dict[tuple[str, str], str]:
        return {
            (r["seed"], r["iteration"]): r["team_return"] for r in rows if r["method"] == "random"
        }

    theirs, ours = random_of(fig2_rows), random_of(here_rows)
    if any(theirs.get(k, v) != v for k, v in ours.items()):
        raise ValueError("the random policy's returns differ from Fig. 2's: not the same setting")
    rows = fig2_rows + [{**r, "label": r["method"]} for r in here_rows if r["method"] != "random"]
    runs: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        runs[(r["label"], r["seed"])].append(r)
    return [r for run in runs.values() if len(run) == ITERATIONS for r in run]


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = cut_rows()
    finals: dict[str, list[float]] = defaultdict(list)
    for label in sorted({r["label"] for r in rows}):
        for seed in sorted({r["seed"] for r in rows if r["label"] == label}):
            run = sorted(
                (r for r in rows if r["label"] == label and r["seed"] == seed),
                key=lambda r: int(r["iteration"]),
            )
            finals[label].append(fig2.final_of(run))
    print(f"Treasure N = 8, iterations 0-{ITERATIONS - 1} (final: the last 10%)")
    print()
    print("| row | seeds | final team return | row − MATRPO | row − centralized |")
    print("|---|---|---|---|---|")
    for label, values in sorted(finals.items(), key=lambda kv: -sum(kv[1]) / len(kv[1])):
        mean, half, n = fig2.interval(values)
        diffs = []
        for ref in ("matrpo", "centralized"):
            if label == ref or not finals.get(ref):
                diffs.append("–")
                continue
            d, h = fig2.welch_difference(values, finals[ref])
            diffs.append(f"{fig2.fmt(d)} ± {fig2.fmt(h)}")
        print(f"| {label} | {n} | {fig2.fmt(mean)} ± {fig2.fmt(half)} | {' | '.join(diffs)} |")
    print()
    print("One change at a time (each row minus the next; Welch):")
    print()
    print("| step | difference |")
    print("|---|---|")
    chain = [label for label in CHAIN if finals.get(label)]
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        d, h = fig2.welch_difference(finals[a], finals[b])
        print(f"| {a} − {b} | {fig2.fmt(d)} ± {fig2.fmt(h)} |")
    print()
    print("Differences: Welch 95% intervals.")
    fig, ax = plt.subplots(figsize=(8, 5))
    plot_methods(
        ax, rows, f"treasure collection N = 8, first {ITERATIONS} iterations", lambda r: r["label"]
    )
    fig.tight_layout()
    fig.savefig(HERE / "compare.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
