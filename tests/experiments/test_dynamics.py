"""results/fig2/dynamics.py: the MATRPO rows' training dynamics, on a tiny fake sweep."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest

from matrpo.experiments import FIELDS

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def dynamics(monkeypatch):
    spec = importlib.util.spec_from_file_location(
        "dynamics", ROOT / "results" / "fig2" / "dynamics.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    # a window of 2 and spans of 3 iterations, so that 7 iterations show every case
    monkeypatch.setattr(module, "WINDOW", 2)
    monkeypatch.setattr(module, "SPAN", 3)
    return module


def write_sweep(folder: Path, runs: dict[int, list[list] | None], total: int) -> None:
    """A sweep folder: its manifest and the rows (return, wall_s, residual, kl, acting, update_s)
    of the runs given rows; None is a run not finished."""
    folder.mkdir(parents=True)
    manifest = {"runs": [{"name": "random_seed0", "method": "random", "seed": 0}]}
    manifest["runs"][0].update(iterations=total, status="done")
    rows = [
        ["random", "navigation", 3, 0, k, 10 * k, -500.0, k, "", "", "", ""] for k in range(total)
    ]
    for seed, mine in runs.items():
        manifest["runs"].append(
            {
                "name": f"matrpo_seed{seed}",
                "method": "matrpo",
                "seed": seed,
                "iterations": total,
                "status": "pending" if mine is None else "done",
            }
        )
        for k, values in enumerate(mine or []):
            rows.append(["matrpo", "navigation", 3, seed, k, 10 * (k + 1), *values])
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with (folder / "returns.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(FIELDS)
        writer.writerows(rows)


RISE_AND_FALL = [-50.0, -30.0, -10.0, -20.0, -40.0, -60.0, -70.0]
WALL = [2.0, 4.0, 100.0, 102.0, 105.0, 108.0, 110.0]  # iteration 2 was paused (96 s)


def paper_rows(returns=RISE_AND_FALL) -> list[list]:
    return [
        [ret, wall, 0.1 * (k + 1), 0.004, 0.001 * (k % 3), 5.0 + k]
        for k, (ret, wall) in enumerate(zip(returns, WALL, strict=True))
    ]


def test_run_figures_and_span_medians(dynamics, tmp_path):
    write_sweep(tmp_path / "nav3" / "matrpo_paper", {0: paper_rows(), 1: None}, total=7)
    runs = dynamics.finished_runs(tmp_path / "nav3" / "matrpo_paper")
    assert list(runs) == [0]  # the unfinished seed and the random rows are left out
    f = dynamics.run_figures(runs[0])
    # the last 10% of 7 iterations is the last one; the best pair is iterations 2–3
    assert f["final"] == -70.0
    assert (f["best"], f["best_from"], f["best_to"]) == (-15.0, 2, 3)
    assert f["closing"] == pytest.approx(-170.0 / 3)  # the last 3 iterations
    spans = dynamics.span_medians(runs[0])
    assert [(s["from"], s["to"]) for s in spans] == [(0, 2), (3, 5), (6, 6)]
    assert spans[0]["admm_residual"] == pytest.approx(0.2)
    assert spans[1]["update_s"] == pytest.approx(9.0)
    assert spans[1]["acting_kl"] == pytest.approx(0.001)
    # per-iteration wall seconds 2, 2, 96 → median 2: a pause does not move it
    assert spans[0]["s_per_iteration"] == pytest.approx(2.0)
    assert spans[1]["s_per_iteration"] == pytest.approx(3.0)


def test_render_gives_each_row_and_its_interval(dynamics, tmp_path):
    write_sweep(tmp_path / "nav3" / "matrpo_paper", {0: paper_rows(), 1: None}, total=7)
    later = [r - 10.0 for r in RISE_AND_FALL]
    write_sweep(tmp_path / "nav3" / "matrpo", {0: paper_rows(), 1: paper_rows(later)}, total=7)
    text = dynamics.render(tmp_path)
    assert "paper-faithful (`matrpo_paper`): 1 of 2 seeds finished" in text
    assert "the defaults (`matrpo`): 2 of 2 seeds finished" in text
    assert "| 0 | -70.0 | -15.0 (2–3) | -56.7 |" in text
    # two seeds −70 and −80: mean −75, t(0.975, 1) · 5 = 63.5
    assert "| over seeds | -75.0 ± 63.5 |" in text
    assert "| 0 | 3–5 | 0.50 | 0.0040 | 0.0010 | 9.00 | 3.0 |" in text
    assert "nav6" not in text  # no folder, no section


def test_a_run_with_missing_iterations_is_an_error(dynamics, tmp_path):
    sweep = tmp_path / "nav3" / "matrpo"
    write_sweep(sweep, {0: paper_rows()}, total=7)
    with (sweep / "returns.csv").open() as f:
        rows = list(csv.DictReader(f))
    for row in rows:  # iteration 3 appears twice, iteration 4 not at all
        if row["method"] == "matrpo" and row["iteration"] == "4":
            row["iteration"] = "3"
    with (sweep / "returns.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    with pytest.raises(ValueError, match="seed 0 has not every iteration once"):
        dynamics.finished_runs(sweep)


@pytest.mark.filterwarnings("error")
def test_csvs_before_the_admm_columns_show_dashes(dynamics, tmp_path):
    sweep = tmp_path / "nav3" / "matrpo"
    write_sweep(sweep, {0: [row[:2] + [""] * 4 for row in paper_rows()]}, total=7)
    text = dynamics.render(tmp_path)
    assert "| 0 | 0–2 | – | – | – | – | 2.0 |" in text
