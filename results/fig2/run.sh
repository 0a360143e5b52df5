#!/usr/bin/env bash
# The paper's Fig. 2 at the paper's budget (Table I: 500 iterations x 10k steps, 5 seeds):
# navigation N = 3 and 6, treasure collection N = 8 (6 + 2) and N = 12 (9 + 3), in the order
# of issue 15. Per setting one sweep of the baselines (random, centralized and independent
# TRPO) and one of MATRPO with the defaults; then the paper-faithful MATRPO (the first ADMM
# step) as a second row. Table I's delta/N, K and beta come from matrpo-experiment's defaults.
# After each setting's baselines, centralized TRPO with the joint bound N * delta/N
# (0.009, 0.018, 0.008, 0.012): the sum of MATRPO's per-agent bounds. Then centralized TRPO
# whose line search first tries the quadratic estimate of the KL boundary, as MATRPO's final
# line search does (update.trpo_kl_estimate; the plain halving reaches 0.3-0.55 of delta, 0.8 on N = 12):
# treasure N = 8's right after its joint bound, the other settings' after N = 12's baselines.
# Each sweep resumes where a session stopped it (matrpo-experiment --resume): rerun this file.
# Stop it with SIGTERM or SIGINT to its process group (kill -TERM -PGID): every run keeps its
# last finished iteration.
#
# LANES=2 (the default) runs two lanes side by side, one run at a time each (one torch thread
# per run): the baselines and then the paper-faithful rows in one, MATRPO in the other, each
# in the settings' order. A sweep of 5 runs at two at a time leaves a core idle while its last
# run finishes alone (up to an hour for MATRPO); two lanes keep both cores busy until one lane
# is done. LANES=1 runs the sweeps in turn, setting by setting, with JOBS runs at a time.
# ONLY=matrpo (or ONLY=baselines) runs that one lane: to restart a lane that stopped while the
# other runs on (a second run.sh of both lanes would find the other's sweep locked and stop).
# FIG2_OUT and FIG2_BUDGET replace the output folder and the budget, to try the script small.
# Regenerate the figure and tables with .venv/bin/python results/fig2/fig2.py at any time.
set -euo pipefail
cd "$(dirname "$0")/../.."
# a fresh clone: the locked environment first (as make demo / make test do)
[ -x .venv/bin/matrpo-experiment ] || make .venv/.installed
OUT=${FIG2_OUT:-results/fig2}
BUDGET=${FIG2_BUDGET:-"--seeds 0 1 2 3 4 --iterations 500 --episodes 100 --steps 100"}
LANES=${LANES:-2}
ONLY=${ONLY:-}  # with two lanes: run only this one (baselines or matrpo), e.g. to restart it
case "$ONLY" in ""|baselines|matrpo) ;; *) echo "run.sh: ONLY must be baselines or matrpo" >&2; exit 2;; esac
[ -z "$ONLY" ] || [ "$LANES" != 1 ] || { echo "run.sh: ONLY picks one of the two lanes: not with LANES=1" >&2; exit 2; }
JOBS=${JOBS:-2}
[ "$LANES" = 1 ] || JOBS=1
sweep() {  # sweep DIR ARGS...: start it, or resume it if a session already started it
    local dir=$OUT/$1; shift
    if [ -f "$dir/manifest.json" ]; then .venv/bin/matrpo-experiment --resume "$dir" --jobs "$JOBS"
    else .venv/bin/matrpo-experiment "$@" $BUDGET --jobs "$JOBS" --out "$dir"; fi
}
NAV3="--task navigation --agents 3"
NAV6="--task navigation --agents 6"
TR8="--task treasure --hunters 6 --banks 2"
TR12="--task treasure --hunters 9 --banks 3"
# the first ADMM step spelled out (results/admm_variants' "today")
PAPER="--set schedule=cyclic --set update.primal=fisher --set update.other_heads=network --set update.guard=true --set update.final_line_search=false --set update.cg_recycle=0 --set update.primal_cg_iters=10 --set update.link_values=exact --set update.admm_tol=0 --set update.admm_patience=0 --set update.guard_keeps_previous=true"
baselines() { sweep "$1/baselines" --methods centralized independent $2; }
# centralized TRPO with the joint bound N * delta/N that MATRPO's per-agent bounds add up to,
# against its default delta = delta/N (results/README.md): joint_bound SETTING ARGS KL
joint_bound() { sweep "$1/centralized_joint" --methods centralized $2 --max-kl "$3"; }
matrpo() { sweep "$1/matrpo" --methods matrpo $2; }
# centralized TRPO with the line search of MATRPO's final step: estimate SETTING ARGS
estimate() { sweep "$1/centralized_estimate" --methods centralized $2 --set update.trpo_kl_estimate=true; }
paper_rows() {
    sweep nav3/matrpo_paper --methods matrpo $NAV3 $PAPER
    sweep nav6/matrpo_paper --methods matrpo $NAV6 $PAPER
    sweep treasure8/matrpo_paper --methods matrpo $TR8 $PAPER
    sweep treasure12/matrpo_paper --methods matrpo $TR12 $PAPER
}
if [ "$LANES" = 1 ]; then
    baselines nav3 "$NAV3"; joint_bound nav3 "$NAV3" 0.009; matrpo nav3 "$NAV3"
    baselines nav6 "$NAV6"; joint_bound nav6 "$NAV6" 0.018; matrpo nav6 "$NAV6"
    baselines treasure8 "$TR8"; joint_bound treasure8 "$TR8" 0.008; estimate treasure8 "$TR8"
    matrpo treasure8 "$TR8"
    baselines treasure12 "$TR12"; joint_bound treasure12 "$TR12" 0.012
    matrpo treasure12 "$TR12"
    estimate nav3 "$NAV3"; estimate nav6 "$NAV6"; estimate treasure12 "$TR12"
    paper_rows
else
    lanes=()
    if [ "$ONLY" != matrpo ]; then
        (baselines nav3 "$NAV3"; joint_bound nav3 "$NAV3" 0.009
         baselines nav6 "$NAV6"; joint_bound nav6 "$NAV6" 0.018
         baselines treasure8 "$TR8"; joint_bound treasure8 "$TR8" 0.008
         estimate treasure8 "$TR8"
         baselines treasure12 "$TR12"; joint_bound treasure12 "$TR12" 0.012
         estimate nav3 "$NAV3"; estimate nav6 "$NAV6"; estimate treasure12 "$TR12"
         paper_rows) & lanes+=($!)
    fi
    if [ "$ONLY" != baselines ]; then
        (matrpo nav3 "$NAV3"; matrpo nav6 "$NAV6"; matrpo treasure8 "$TR8"
         matrpo treasure12 "$TR12") & lanes+=($!)
    fi
    status=0
    for lane in "${lanes[@]}"; do wait "$lane" || status=$?; done
    exit "$status"
fi
