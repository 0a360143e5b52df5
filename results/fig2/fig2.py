"""The paper's Fig. 2 and its tables, recomputed from the committed sweeps' returns.csv.

    .venv/bin/python results/fig2/fig2.py          # writes fig2.png and tables.md here

Each setting of Table I is a folder here (`nav3`, `nav6`, `treasure8`, `treasure12`) holding one
or more `matrpo-experiment` sweeps (`run.sh` starts or resumes them). Only finished runs are
in a sweep's returns.csv, so only they are drawn and tabled; the runs a manifest plans and has
not finished are listed, with the iterations of a run in progress where its checkpoints are
on this machine (`runs/` is not committed).

Per setting: the mean team return over seeds with its 95% Student-t band against environment
steps, the random policy as a dashed line (one panel each); and a table of the final return
(per seed the mean of the last 10% of iterations, then mean ± 95% half-width over seeds), the
share of the random → centralized gap (none where the centralized row does not end above
random: there is no gap to close), whether the MATRPO and independent intervals are
separated, and MATRPO − centralized with its 95% Welch interval and whether it is above,
within or below it (the paper's claim: MATRPO is about as good as centralized TRPO), against
every centralized row (a sweep of centralized TRPO with another trust region is one). A run's
label is its method, with its sweep's folder name when that is not `matrpo` or `baselines`
(e.g. a paper-faithful MATRPO row). Below, every run: seeds, iterations, final return, wall
time and the machine (per span of iterations where sessions on different machines trained it;
iterations trained before runs recorded their sessions show the machine the sweep was created
on).
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from matrpo.experiments import confidence_band, plot_methods, student_t_quantile
from matrpo.sweep import SESSIONS, machine_spans, read_sessions

HERE = Path(__file__).resolve().parent
SETTINGS = {
    "nav3": "navigation N = 3",
    "nav6": "navigation N = 6",
    "treasure8": "treasure collection N = 8 (6 hunters + 2 banks)",
    "treasure12": "treasure collection N = 12 (9 hunters + 3 banks)",
}
PLAIN_SWEEPS = {"matrpo", "baselines"}
"""sweep folders whose runs are labelled by their method alone."""
FINAL_FRACTION = 0.1


def label(sweep: str, method: str) -> str:
    return method if sweep in PLAIN_SWEEPS or method == "random" else f"{method} [{sweep}]"


def read_setting(folder: Path) -> tuple[list[dict], list[dict]]:
    """(rows of every finished run, one record per planned run), from each sweep in `folder`.

    The random policy is in every sweep of a setting; its rows must agree (it is
    deterministic per seed) and are kept once."""
    rows: list[dict] = []
    planned: list[dict] = []
    seen: dict[tuple[str, str], list[float]] = {}
    for manifest_path in sorted(folder.glob("*/manifest.json")):
        sweep = manifest_path.parent.name
        manifest = json.loads(manifest_path.read_text())
        returns = manifest_path.parent / "returns.csv"
        finished: list[dict] = []
        if returns.exists():
            with returns.open() as f:
                finished = list(csv.DictReader(f))
        by_run: dict[tuple[str, str], list[dict]] = {}
        for r in finished:
            by_run.setdefault((r["method"], r["seed"]), []).append(r)
        for run in manifest["runs"]:
            key = (run["method"], str(run["seed"]))
            mine = sorted(by_run.get(key, []), key=lambda r: int(r["iteration"]))
            local = manifest_path.parent / "runs" / run["name"] / "rows.jsonl"
            in_progress = 0
            if not mine and local.exists():
                with local.open() as f:
                    in_progress = sum(1 for _ in f)
            record = {
                "setting": folder.name,
                "sweep": sweep,
                "label": label(sweep, run["method"]),
                "method": run["method"],
                "seed": run["seed"],
                "planned": run["iterations"],
                "iterations": len(mine),
                "in_progress": in_progress,
                "status": run["status"],
                "machine": machines(
                    run.get("sessions") or read_sessions(local.with_name(SESSIONS)),
                    len(mine) or in_progress,
                    manifest.get("machine", "?"),
                ),
                "wall_h": float(mine[-1]["wall_s"]) / 3600 if mine else math.nan,
                "env_steps": int(mine[-1]["env_steps"]) if mine else 0,
                "final": final_of(mine) if mine else math.nan,
            }
            if run["method"] == "random":
                # in every sweep of the setting: kept once, a finished copy over an unfinished
                returns_here = [float(r["team_return"]) for r in mine]
                if key in seen:
                    if mine and seen[key] and returns_here != seen[key]:
                        raise ValueError(f"{folder}: random seed {key[1]} differs between sweeps")
                    if not mine or seen[key]:
                        continue
                    planned[:] = [p for p in planned if (p["method"], str(p["seed"])) != key]
                seen[key] = returns_here
            planned.append(record)
            rows += [{**r, "label": record["label"]} for r in mine]
    return rows, planned


def machines(sessions: Sequence[dict], iterations: int, earlier: str) -> str:
    """The machine that trained a run's `iterations`, or, for several, which trained which
    ("0–143: A; 144–499: B"); `earlier` for iterations before its first session record;
    "–" for a run not begun."""
    spans = machine_spans(sessions, iterations, earlier)
    if len(spans) <= 1:
        return spans[0][2] if spans else "–"
    return "; ".join(f"{first}–{last}: {name}" for first, last, name in spans)


def final_of(rows: Sequence[dict]) -> float:
    """The mean team return over the last 10% of a run's iterations."""
    first = len(rows) - max(1, round(len(rows) * FINAL_FRACTION))
    return float(np.mean([float(r["team_return"]) for r in rows[first:]]))


def interval(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, 95% Student-t half-width, n) over seeds; NaN half-width below two seeds."""
    if not values:
        return math.nan, math.nan, 0
    mean, half = confidence_band(np.array(values)[:, None])
    return float(mean[0]), (float(half[0]) if len(values) > 1 else math.nan), len(values)


def welch_difference(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """mean(a) − mean(b) and its 95% half-width (Welch: unequal variances, Welch–Satterthwaite
    degrees of freedom); NaN half-width below two values on a side or with no spread."""
    if len(a) < 2 or len(b) < 2:
        return float(np.mean(a)) - float(np.mean(b)), math.nan
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    if va + vb == 0:
        return float(np.mean(a) - np.mean(b)), math.nan
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    half = student_t_quantile(0.975, dof) * math.sqrt(va + vb)
    return float(np.mean(a) - np.mean(b)), float(half)


def fmt(x: float, digits: int = 1) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def gap_share(value: float, rnd: float, ref: float) -> float:
    """(value − random) / (ref − random): the share of the random → ref gap that `value`
    closes; nan unless ref ends above the random policy (else there is no gap to close, and
    the ratio's sign would flip the comparison)."""
    return (value - rnd) / (ref - rnd) if ref > rnd else math.nan


def setting_table(planned: Sequence[dict]) -> list[str]:
    done = [p for p in planned if p["status"] == "done" and p["iterations"] == p["planned"]]
    finals = {}
    for lab in sorted({p["label"] for p in planned}):
        finals[lab] = interval([p["final"] for p in done if p["label"] == lab])
    seeds_planned = Counter(p["label"] for p in planned)
    rnd, cen = finals.get("random", (math.nan,))[0], finals.get("centralized", (math.nan,))[0]
    lines = [
        "| method | seeds done / planned | final team return (± 95%) | gap closed |",
        "|---|---|---|---|",
    ]
    for lab, (mean, half, n) in finals.items():
        gap = gap_share(mean, rnd, cen) if lab not in ("random", "centralized") else math.nan
        share = "–" if math.isnan(gap) else f"{gap:.0%}"
        lines.append(
            f"| {lab} | {n} / {seeds_planned[lab]} | {fmt(mean)} ± {fmt(half)} | {share} |"
        )
    below = "No gap shares to {} ({}): it does not end above the random policy ({})."
    if cen <= rnd:
        lines += ["", below.format("centralized", fmt(cen), fmt(rnd))]
    for other in (lab for lab in finals if lab.startswith("centralized [")):
        ref = finals[other][0]  # another trust region: the same gap shares against it
        if math.isnan(ref) or math.isnan(rnd):  # none of its runs (or random's) done yet
            continue
        if ref <= rnd:
            lines += ["", below.format(other, fmt(ref), fmt(rnd))]
            continue
        shares = [
            f"{lab} {gap_share(finals[lab][0], rnd, ref):.0%}"
            for lab in finals
            # a row with no run done yet has no share to give
            if lab != "random" and not lab.startswith("centralized") and finals[lab][2] > 0
        ]
        lines += ["", f"Gap closed to {other} ({fmt(ref)}) instead: " + ", ".join(shares) + "."]

    def unfinished(*labels: str) -> str:
        """Which rows of `labels` have planned seeds still out ("" when none): a verdict is
        given only over all of a row's seeds (a result needs 5 or more)."""
        out = [
            f"{lab} {finals[lab][2]} of {seeds_planned[lab]}"
            for lab in labels
            if finals[lab][2] < seeds_planned[lab]
        ]
        return f"seeds done: {', '.join(out)}, no verdict yet" if out else ""

    mat, ind = finals.get("matrpo"), finals.get("independent")
    if mat and ind and mat[2] > 1 and ind[2] > 1:
        apart = mat[0] - mat[1] > ind[0] + ind[1] or mat[0] + mat[1] < ind[0] - ind[1]
        verdict = unfinished("matrpo", "independent") or (
            f"intervals {'separated' if apart else 'overlap'}"
        )
        lines.append("")
        lines.append(
            f"MATRPO vs independent: {verdict} "
            f"({fmt(mat[0])} ± {fmt(mat[1])} against {fmt(ind[0])} ± {fmt(ind[1])})."
        )
    # every MATRPO row against every centralized row (e.g. one with another trust region)
    centrals = [lab for lab in finals if lab.startswith("centralized")]
    for lab in finals:
        mine = [p["final"] for p in done if p["label"] == lab]
        for cen_lab in centrals:
            central = [p["final"] for p in done if p["label"] == cen_lab]
            if not lab.startswith("matrpo") or len(mine) < 2 or len(central) < 2:
                continue
            diff, half = welch_difference(mine, central)
            if partial := unfinished(lab, cen_lab):
                verdict = partial
            elif math.isnan(half):  # neither row spreads over its seeds
                verdict = "no interval (no spread over seeds)"
            elif diff - half > 0:
                verdict = f"above {cen_lab}, the interval excludes 0"
            elif diff + half >= 0:
                verdict = f"not below {cen_lab} within the interval"
            else:
                verdict = f"below {cen_lab}"
            lines += [
                "",
                f"{lab} − {cen_lab}: {diff:+.1f} ± {fmt(half)} (Welch 95%): {verdict}.",
            ]
    return lines


def run_table(planned: Sequence[dict]) -> list[str]:
    lines = [
        "| sweep | method | seed | iterations | env steps | final return | wall h | machine |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in planned:
        done = f"{p['iterations']} / {p['planned']}"
        if p["in_progress"]:
            done = f"0 / {p['planned']} ({p['in_progress']} in progress)"
        lines.append(
            f"| {p['sweep']} | {p['method']} | {p['seed']} | {done}"
            f" | {p['env_steps']:,} | {fmt(p['final'])} | {fmt(p['wall_h'], 2)} | {p['machine']} |"
        )
    return lines


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    text = [
        "# Fig. 2 tables (generated by `results/fig2/fig2.py`; do not edit)",
        "",
        "Final team return: per seed the mean over the last 10% of iterations, then mean ± 95%",
        "Student-t half-width over the finished seeds. Gap closed: (method − random) /",
        "(centralized − random). Only runs that finished every planned iteration count;",
        "a comparison gives its verdict once every planned seed of both rows is done.",
        "Machine: per span of a run's iterations, from the records of the sessions that",
        "trained it; iterations before its first record show the machine its sweep recorded",
        "when created.",
    ]
    for ax, (name, title) in zip(axes.flat, SETTINGS.items(), strict=True):
        folder = HERE / name
        rows, planned = read_setting(folder) if folder.is_dir() else ([], [])
        text += ["", f"## {title}", ""]
        if not planned:
            ax.set_title(f"{title}: not run yet")
            ax.set_axis_off()
            text.append("Not run yet.")
            continue
        if rows:
            plot_methods(ax, rows, title, label_of=lambda r: r["label"])
        else:
            ax.set_title(f"{title}:\nno run finished yet")
            ax.set_axis_off()
        text += setting_table(planned) + ["", "Every run:", ""] + run_table(planned)
    fig.tight_layout()
    fig.savefig(HERE / "fig2.png", dpi=100)
    plt.close(fig)
    (HERE / "tables.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
