"""Where the time of a multi-process run went, iteration by iteration.

    .venv/bin/python results/nav3_paper/phase_times.py results/nav3_paper/runs/matrpo_seed0

Reads every agent's metrics.jsonl and the env server's returns.jsonl of a `matrpo-run`
directory; prints, per block of iterations, the mean seconds per iteration (from the env
server's wall clock) and each phase's mean over agents (`time/rollout_s`, `time/critic_s`,
`time/admm_compute_s`, `time/admm_wait_s`), the CG iterations per solve and the end-of-ADMM
residual; writes `<out>/phase_times.png` (default: this folder).
"""

from __future__ import annotations

import argparse
import json
import statistics
from itertools import pairwise
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PHASES = ("time/rollout_s", "time/critic_s", "time/admm_compute_s", "time/admm_wait_s")
OTHER = ("cg/iterations", "admm/residual_last")


def read(run_dir: Path) -> tuple[list[float], list[dict[str, float]]]:
    """Seconds of each iteration (env server clock) and each iteration's agent-mean metrics."""
    rows = [json.loads(x) for x in (run_dir / "env_server" / "returns.jsonl").open()]
    walls = [rows[0]["wall_s"]] + [b["wall_s"] - a["wall_s"] for a, b in pairwise(rows)]
    agents = sorted(run_dir.glob("agent_*/metrics.jsonl"))
    per_agent = [[json.loads(x) for x in p.open()] for p in agents]
    n = min(len(walls), *(len(m) for m in per_agent))
    means = [
        {k: statistics.mean(m[i][k] for m in per_agent) for k in PHASES + OTHER} for i in range(n)
    ]
    return walls[:n], means


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--block", type=int, default=50, help="iterations per printed row")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = p.parse_args()
    walls, means = read(args.run_dir)
    head = ["iterations", "s/iter", *(k.split("/")[1] for k in PHASES + OTHER)]
    print(" | ".join(head))
    for start in range(0, len(walls), args.block):
        sl = slice(start, start + args.block)
        cells = [f"{start}–{min(start + args.block, len(walls)) - 1}"]
        cells.append(f"{statistics.mean(walls[sl]):.2f}")
        cells += [f"{statistics.mean(m[k] for m in means[sl]):.2f}" for k in PHASES + OTHER]
        print(" | ".join(cells))
    print(f"total {sum(walls) / 60:.1f} min over {len(walls)} iterations")
    fig, ax = plt.subplots(figsize=(8, 4))
    its = range(len(walls))
    ax.plot(its, walls, lw=0.8, color="black", label="iteration (env server clock)")
    for k in PHASES:
        ax.plot(its, [m[k] for m in means], lw=0.8, label=k)
    ax.set_xlabel("policy iteration")
    ax.set_ylabel("seconds")
    ax.legend(fontsize=8)
    ax.set_title(args.run_dir.name)
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "phase_times.png", dpi=120)


if __name__ == "__main__":
    main()
