"""results/fig2/fig2.py: the Fig. 2 tables from sweep folders, on a tiny fake sweep."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FIELDS = ["method", "task", "n_agents", "seed", "iteration", "env_steps", "team_return", "wall_s"]


def load_fig2():
    spec = importlib.util.spec_from_file_location("fig2", ROOT / "results" / "fig2" / "fig2.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_sweep(folder: Path, runs: dict[tuple[str, int], list[float] | None], total: int = 10):
    """A sweep folder: manifest with every run, returns.csv with the finished ones' rows."""
    folder.mkdir(parents=True)
    manifest = {"machine": "test machine", "runs": []}
    rows = []
    for (method, seed), returns in runs.items():
        done = returns is not None and len(returns) == total
        manifest["runs"].append(
            {
                "name": f"{method}_seed{seed}",
                "method": method,
                "seed": seed,
                "iterations": total,
                "status": "done" if done else "pending",
            }
        )
        for k, value in enumerate(returns if done else []):
            rows.append([method, "navigation", 3, seed, k, 100 * (k + 1), value, 2.0 * (k + 1)])
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with (folder / "returns.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(FIELDS)
        writer.writerows(rows)


def test_final_returns_gap_and_separation_from_the_sweeps(tmp_path):
    fig2 = load_fig2()
    flat = [0.0] * 9
    write_sweep(
        tmp_path / "nav3" / "baselines",
        {
            ("random", 0): flat + [-100.0],
            ("random", 1): flat + [-100.0],
            ("centralized", 0): flat + [0.0],
            ("centralized", 1): flat + [0.0],
            ("independent", 0): flat + [-90.0],
            ("independent", 1): flat + [-92.0],
        },
    )
    matrpo = {
        ("random", 0): flat + [-100.0],
        ("random", 1): flat + [-100.0],
        ("matrpo", 0): flat + [-10.0],
        ("matrpo", 1): flat + [-12.0],
        ("matrpo", 2): None,
    }
    write_sweep(tmp_path / "nav3" / "matrpo", matrpo)
    rows, planned = fig2.read_setting(tmp_path / "nav3")
    # the random policy is kept once although both sweeps have it
    assert sum(1 for p in planned if p["method"] == "random") == 2
    final = {(p["method"], p["seed"]): p["final"] for p in planned}
    assert final[("matrpo", 0)] == -10.0  # the last 10% of 10 iterations is the last one
    assert math.isnan(final[("matrpo", 2)])
    table = "\n".join(fig2.setting_table(planned))
    assert "| matrpo | 2 / 3 | -11.0 ± 12.7 | 89% |" in table  # t(0.975, 1) · 1 = 12.7
    # Welch: var(−10, −12)/2 = 1 against centralized's 0, so 1 degree of freedom: t · 1 = 12.7;
    # with a seed still out the numbers are shown and the verdict waits
    assert "matrpo − centralized: -11.0 ± 12.7 (Welch 95%): seeds done: matrpo 2 of 3," in table
    assert "MATRPO vs independent: seeds done: matrpo 2 of 3, no verdict yet" in table
    assert {r["label"] for r in rows} == {"random", "centralized", "independent", "matrpo"}
    # the third seed ends at +19: −10, −12, +19 have mean −1, SD √301 = 17.35, so the interval
    # is t(0.975, 2) · 17.35 / √3 = 43.1 (Welch against centralized's zero spread: the same)
    shutil.rmtree(tmp_path / "nav3" / "matrpo")
    write_sweep(tmp_path / "nav3" / "matrpo", {**matrpo, ("matrpo", 2): flat + [19.0]})
    table = "\n".join(fig2.setting_table(fig2.read_setting(tmp_path / "nav3")[1]))
    assert "| matrpo | 3 / 3 | -1.0 ± 43.1 | 99% |" in table
    assert "MATRPO vs independent: intervals separated" in table  # −44.1 > −91 + 12.7
    assert "matrpo − centralized: -1.0 ± 43.1 (Welch 95%): not below centralized" in table


def test_random_rows_that_differ_between_sweeps_are_an_error(tmp_path):
    fig2 = load_fig2()
    write_sweep(tmp_path / "s" / "a", {("random", 0): [1.0] * 10})
    write_sweep(tmp_path / "s" / "b", {("random", 0): [2.0] * 10})
    with pytest.raises(ValueError, match="random seed 0 differs"):
        fig2.read_setting(tmp_path / "s")


def test_matrpo_is_compared_with_every_centralized_row(tmp_path):
    fig2 = load_fig2()
    write_sweep(
        tmp_path / "s" / "matrpo", {("matrpo", 0): [-10.0] * 10, ("matrpo", 1): [-12.0] * 10}
    )
    write_sweep(
        tmp_path / "s" / "centralized_joint",
        {("centralized", 0): [-20.0] * 10, ("centralized", 1): [-22.0] * 10},
    )
    _, planned = fig2.read_setting(tmp_path / "s")
    table = "\n".join(fig2.setting_table(planned))
    # var(−10, −12)/2 + var(−20, −22)/2 = 2, Welch ν = 2: t(0.975, 2) · √2 = 6.1
    assert (
        "matrpo − centralized [centralized_joint]: +10.0 ± 6.1 (Welch 95%): above "
        "centralized [centralized_joint], the interval excludes 0." in table
    )
    assert "matrpo − centralized:" not in table  # no plain centralized row here
    # random −30 (below): matrpo's −11 closes (−11 + 30) / (−21 + 30) = 211% of that gap
    write_sweep(tmp_path / "s" / "baselines", {("random", 0): [-30.0] * 10})
    _, planned = fig2.read_setting(tmp_path / "s")
    table = "\n".join(fig2.setting_table(planned))
    assert "Gap closed to centralized [centralized_joint] (-21.0) instead: matrpo 211%." in table
    # a second MATRPO row with no run done yet gives no share (not "nan%")
    write_sweep(tmp_path / "s" / "matrpo_paper", {("matrpo", 0): [-10.0] * 3})
    _, planned = fig2.read_setting(tmp_path / "s")
    table = "\n".join(fig2.setting_table(planned))
    assert "| matrpo [matrpo_paper] | 0 / 1 | – ± – | – |" in table
    assert "Gap closed to centralized [centralized_joint] (-21.0) instead: matrpo 211%." in table
    assert "nan" not in table
    # a joint-bound sweep with no run done yet: no shares against it
    write_sweep(tmp_path / "t" / "centralized_joint", {("centralized", 0): [-20.0] * 3})
    write_sweep(tmp_path / "t" / "matrpo", {("matrpo", 0): [-10.0] * 10})
    write_sweep(tmp_path / "t" / "baselines", {("random", 0): [-30.0] * 10})
    table = "\n".join(fig2.setting_table(fig2.read_setting(tmp_path / "t")[1]))
    assert "| centralized [centralized_joint] | 0 / 1 | – ± – | – |" in table
    assert "instead" not in table and "nan" not in table


def test_no_gap_shares_to_a_centralized_row_below_random(tmp_path):
    """A share of a negative gap would flip the comparison: matrpo above a centralized row
    that ends below random would read as a negative share."""
    fig2 = load_fig2()
    write_sweep(tmp_path / "s" / "baselines", {("random", 0): [-30.0] * 10})
    write_sweep(tmp_path / "s" / "centralized_joint", {("centralized", 0): [-40.0] * 10})
    write_sweep(tmp_path / "s" / "matrpo", {("matrpo", 0): [-10.0] * 10})
    table = "\n".join(fig2.setting_table(fig2.read_setting(tmp_path / "s")[1]))
    assert (
        "No gap shares to centralized [centralized_joint] (-40.0): it does not end above the"
        " random policy (-30.0)." in table
    )
    assert "instead" not in table and "| matrpo | 1 / 1 | -10.0 ± – | – |" in table
    # one seed a row: no Welch line; two flat seeds each: no interval, not "below"
    assert "Welch" not in table
    write_sweep(tmp_path / "u" / "baselines", {("centralized", s): [-50.0] * 10 for s in (0, 1)})
    write_sweep(tmp_path / "u" / "matrpo", {("matrpo", s): [-10.0] * 10 for s in (0, 1)})
    table = "\n".join(fig2.setting_table(fig2.read_setting(tmp_path / "u")[1]))
    assert (
        "matrpo − centralized: +40.0 ± – (Welch 95%): no interval (no spread over seeds)." in table
    )
    # the same for the plain centralized row: its column stays empty
    write_sweep(
        tmp_path / "t" / "baselines",
        {("random", 0): [-30.0] * 10, ("centralized", 0): [-30.0] * 10},
    )
    write_sweep(tmp_path / "t" / "matrpo", {("matrpo", 0): [-10.0] * 10})
    table = "\n".join(fig2.setting_table(fig2.read_setting(tmp_path / "t")[1]))
    assert "| matrpo | 1 / 1 | -10.0 ± – | – |" in table
    assert "No gap shares to centralized (-30.0): it does not end above the random policy" in table


def test_a_sweep_other_than_matrpo_or_baselines_labels_its_rows(tmp_path):
    fig2 = load_fig2()
    write_sweep(tmp_path / "s" / "matrpo_paper", {("matrpo", 0): [1.0] * 10})
    rows, planned = fig2.read_setting(tmp_path / "s")
    assert planned[0]["label"] == "matrpo [matrpo_paper]"
    assert rows[0]["label"] == "matrpo [matrpo_paper]"


def test_an_unfinished_random_run_gives_way_to_a_finished_one_of_another_sweep(tmp_path):
    fig2 = load_fig2()
    write_sweep(tmp_path / "s" / "a", {("random", 0): None})
    write_sweep(tmp_path / "s" / "b", {("random", 0): [3.0] * 10})
    rows, planned = fig2.read_setting(tmp_path / "s")
    (random_run,) = planned
    assert random_run["sweep"] == "b" and random_run["final"] == 3.0
    assert len(rows) == 10


def test_welch_difference_against_the_textbook_formula():
    fig2 = load_fig2()
    a, b = [1.0, 2.0, 4.0, 7.0], [0.0, 0.5, 0.2]
    diff, half = fig2.welch_difference(a, b)
    # independent: s²/n per side, Welch–Satterthwaite ν, scipy's t quantile
    from scipy import stats

    sa = sum((x - 3.5) ** 2 for x in a) / 3 / 4
    sb = sum((x - 0.7 / 3) ** 2 for x in b) / 2 / 3
    nu = (sa + sb) ** 2 / (sa**2 / 3 + sb**2 / 2)
    assert diff == pytest.approx(3.5 - 0.7 / 3)
    assert half == pytest.approx(stats.t.ppf(0.975, nu) * math.sqrt(sa + sb))
    assert math.isnan(fig2.welch_difference([1.0], b)[1])


def test_the_machine_of_each_run_is_per_span_of_the_sessions_that_trained_it(tmp_path):
    """A finished run's sessions come from the manifest, an unfinished run's from its folder;
    iterations before the first record are the sweep's machine; one machine is given alone."""
    fig2 = load_fig2()
    folder = tmp_path / "s" / "matrpo"
    write_sweep(folder, {("matrpo", 0): [1.0] * 10, ("matrpo", 1): [2.0] * 4, ("matrpo", 2): None})
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["runs"][0]["sessions"] = [
        {"from_iteration": 0, "machine": "A"},
        {"from_iteration": 6, "machine": "B"},
    ]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    local = folder / "runs" / "matrpo_seed1"
    local.mkdir(parents=True)
    (local / "rows.jsonl").write_text("{}\n" * 4)
    (local / "sessions.jsonl").write_text(json.dumps({"from_iteration": 3, "machine": "B"}) + "\n")
    _, planned = fig2.read_setting(tmp_path / "s")
    machine = {p["seed"]: p["machine"] for p in planned}
    assert machine == {0: "0–5: A; 6–9: B", 1: "0–2: test machine; 3–3: B", 2: "–"}
    table = "\n".join(fig2.run_table(planned))
    assert "| 1.0 | 0.01 | 0–5: A; 6–9: B |" in table
    # a finished run's records are the manifest's, whatever its folder still holds
    (folder / "runs" / "matrpo_seed0").mkdir()
    (folder / "runs" / "matrpo_seed0" / "sessions.jsonl").write_text(
        json.dumps({"from_iteration": 0, "machine": "stale"}) + "\n"
    )
    manifest["runs"][0]["sessions"] = [{"from_iteration": 0, "machine": "A"}]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    _, planned = fig2.read_setting(tmp_path / "s")
    assert planned[0]["machine"] == "A"
    # malformed records in a manifest: the sweep's machine
    manifest["runs"][0]["sessions"] = [{"from_iteration": "0", "machine": "A"}]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    _, planned = fig2.read_setting(tmp_path / "s")
    assert planned[0]["machine"] == "test machine"


def test_no_verdict_until_every_planned_seed_of_both_rows_is_done(tmp_path):
    fig2 = load_fig2()
    matrpo = {("matrpo", 0): [-10.0] * 10, ("matrpo", 1): [-12.0] * 10, ("matrpo", 2): None}
    baselines = {
        ("centralized", 0): [-50.0] * 10,
        ("centralized", 1): [-52.0] * 10,
        ("independent", 0): [-80.0] * 10,
        ("independent", 1): [-82.0] * 10,
    }
    write_sweep(tmp_path / "s" / "matrpo", matrpo)
    write_sweep(tmp_path / "s" / "baselines", baselines)
    table = "\n".join(fig2.setting_table(fig2.read_setting(tmp_path / "s")[1]))
    # two of three MATRPO seeds: the numbers are shown, the verdict waits for the third
    assert "matrpo − centralized: +40.0 ± 6.1 (Welch 95%): seeds done: matrpo 2 of 3, no " in table
    assert "MATRPO vs independent: seeds done: matrpo 2 of 3, no verdict yet (-11.0" in table
    assert "above centralized" not in table and "separated" not in table
    matrpo[("matrpo", 2)] = [-11.0] * 10
    write_sweep(tmp_path / "t" / "matrpo", matrpo)
    write_sweep(tmp_path / "t" / "baselines", baselines)
    table = "\n".join(fig2.setting_table(fig2.read_setting(tmp_path / "t")[1]))
    assert "no verdict" not in table
    assert "MATRPO vs independent: intervals separated" in table
    assert "(Welch 95%): above centralized, the interval excludes 0." in table
