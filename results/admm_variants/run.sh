#!/usr/bin/env bash
# The ADMM-step variants of issue 14 on navigation N = 3 at the small budget (60 iterations x
# 2k steps, 5 seeds, the paper's delta/N = 0.003): today's default (Table I: K = 100, beta = 1,
# Fisher closed form, merit guard) with the centralized and independent baselines, and the
# new step (Gauss-Newton H = G + eps*I, copies of the non-acting heads, jacobi rounds, no
# guard, the final KL line search, Krylov recycling) at two betas and with history features.
# Each sweep resumes where a session stopped it (matrpo-experiment --resume); rerun this file.
# To regenerate a finished sweep from scratch, move its directory away first.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=results/admm_variants
EXP=".venv/bin/matrpo-experiment --task navigation --agents 3 --seeds 0 1 2 3 4 --iterations 60 --episodes 20 --steps 100 --jobs 2"
NEW="--admm-activations 20 --set schedule=jacobi --set update.primal=gauss_newton --set update.other_heads=copies --set update.guard=false --set update.final_line_search=true --set update.cg_recycle=40"
CG10="--set update.primal_cg_iters=10 --set update.link_values=exact"  # the primal step of the sweeps made before session 6
sweep() {  # sweep DIR ARGS...: start it, or resume it if a session already started it
    local dir=$OUT/$1; shift
    if [ -f "$dir/manifest.json" ]; then .venv/bin/matrpo-experiment --resume "$dir" --jobs 2
    else $EXP "$@" --out "$dir"; fi
}
sweep gn_copies_jacobi_b3 --methods matrpo $NEW --beta 3 $CG10
STOP="--set update.admm_tol=0.05 --set update.admm_patience=5"  # K of Table I (100) is the cap
sweep gn_copies_jacobi_b3_stop --methods matrpo $NEW --admm-activations 100 --beta 3 $STOP $CG10
# today's default spelled out, so that this line still runs it after the defaults change
TODAY="--set schedule=cyclic --set update.primal=fisher --set update.other_heads=network --set update.guard=true --set update.final_line_search=false --set update.cg_recycle=0 --set update.primal_cg_iters=10 --set update.link_values=exact --set update.admm_tol=0 --set update.admm_patience=0 --set critic.history=none --set network.policy_history=none --set update.guard_keeps_previous=true"
sweep today --methods matrpo centralized independent $TODAY
sweep gn_copies_jacobi_b1_stop --methods matrpo $NEW --admm-activations 100 --beta 1 $STOP $CG10
sweep gn_copies_jacobi_b3_stop_critic_diff --methods matrpo $NEW --admm-activations 100 --beta 3 $STOP --set critic.history=diff $CG10
sweep gn_copies_jacobi_b1_stop_critic_diff --methods matrpo $NEW --admm-activations 100 --beta 1 $STOP --set critic.history=diff $CG10
# session 6: fewer CG iterations per primal step (inexact ADMM; the 2.5-backward-pass budget
# of issue 14 allows about one Gauss-Newton product per step)
sweep gn_copies_jacobi_b1_stop_cg2 --methods matrpo $NEW --admm-activations 100 --beta 1 $STOP --set update.primal_cg_iters=2 --set update.link_values=exact
sweep gn_copies_jacobi_b1_stop_cg4 --methods matrpo $NEW --admm-activations 100 --beta 1 $STOP --set update.primal_cg_iters=4 --set update.link_values=exact
sweep gn_copies_jacobi_b1_stop_cg1 --methods matrpo $NEW --admm-activations 100 --beta 1 $STOP --set update.primal_cg_iters=1 --set update.link_values=exact
# the same default as gn_copies_jacobi_b1_stop with today's code (the per-layer scores), as the control of the cg rows
sweep gn_copies_jacobi_b1_stop_cg10 --methods matrpo $NEW --admm-activations 100 --beta 1 $STOP --set update.primal_cg_iters=10 --set update.link_values=exact
# linear link values (Jx, the paper's eq. 17 model, instead of the exact log-ratios) with one CG iteration: what a step of about two backward passes would exchange
sweep gn_copies_jacobi_b1_stop_cg1_linear --methods matrpo $NEW --admm-activations 100 --beta 1 $STOP --set update.primal_cg_iters=1 --set update.link_values=linear
