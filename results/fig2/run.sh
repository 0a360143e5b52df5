#!/usr/bin/env bash
# The paper's Fig. 2 at the paper's budget (Table I: 500 iterations x 10k steps, 5 seeds):
# navigation N = 3 and 6, treasure collection N = 8 (6 + 2) and N = 12 (9 + 3), in the order
# of issue 15. Per setting one sweep of the baselines (random, centralized and independent
# TRPO) and one of MATRPO with the defaults; last, the paper-faithful MATRPO (the first ADMM
# step) as a second row. Table I's delta/N, K and beta come from matrpo-experiment's defaults.
# Each sweep resumes where a session stopped it (matrpo-experiment --resume): rerun this file.
# JOBS runs at a time (default 2, one torch thread each). Regenerate the figure and tables
# with .venv/bin/python results/fig2/fig2.py at any time.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=results/fig2
JOBS=${JOBS:-2}
BUDGET="--seeds 0 1 2 3 4 --iterations 500 --episodes 100 --steps 100"
sweep() {  # sweep DIR ARGS...: start it, or resume it if a session already started it
    local dir=$OUT/$1; shift
    if [ -f "$dir/manifest.json" ]; then .venv/bin/matrpo-experiment --resume "$dir" --jobs "$JOBS"
    else .venv/bin/matrpo-experiment "$@" $BUDGET --jobs "$JOBS" --out "$dir"; fi
}
NAV3="--task navigation --agents 3"
NAV6="--task navigation --agents 6"
TR8="--task treasure --hunters 6 --banks 2"
TR12="--task treasure --hunters 9 --banks 3"
sweep nav3/baselines --methods centralized independent $NAV3
sweep nav3/matrpo --methods matrpo $NAV3
sweep nav6/baselines --methods centralized independent $NAV6
sweep nav6/matrpo --methods matrpo $NAV6
sweep treasure8/baselines --methods centralized independent $TR8
sweep treasure8/matrpo --methods matrpo $TR8
sweep treasure12/baselines --methods centralized independent $TR12
sweep treasure12/matrpo --methods matrpo $TR12
# the first ADMM step spelled out (results/admm_variants' "today")
PAPER="--set schedule=cyclic --set update.primal=fisher --set update.other_heads=network --set update.guard=true --set update.final_line_search=false --set update.cg_recycle=0 --set update.primal_cg_iters=10 --set update.link_values=exact --set update.admm_tol=0 --set update.admm_patience=0 --set update.guard_keeps_previous=true"
sweep nav3/matrpo_paper --methods matrpo $NAV3 $PAPER
sweep nav6/matrpo_paper --methods matrpo $NAV6 $PAPER
sweep treasure8/matrpo_paper --methods matrpo $TR8 $PAPER
sweep treasure12/matrpo_paper --methods matrpo $TR12 $PAPER
