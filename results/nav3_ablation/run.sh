#!/usr/bin/env bash
# The step-size / ADMM ablation of results/README.md: nav N = 3 at the small budget of nav3_small
# (60 iterations x 2k steps, seeds 0 1 2), one setting changed at a time.
set -euo pipefail
cd "$(dirname "$0")/../.."
EXP=".venv/bin/matrpo-experiment --task navigation --agents 3 --seeds 0 1 2 --iterations 60 --episodes 20 --steps 100 --jobs 2"
OUT=results/nav3_ablation
$EXP --methods matrpo --admm-activations 30 --out $OUT/K30_beta1
$EXP --methods matrpo --admm-activations 10 --out $OUT/K10_beta1
$EXP --methods matrpo --admm-activations 100 --out $OUT/K100_beta1
$EXP --methods matrpo --admm-activations 30 --beta 0.3 --out $OUT/K30_beta0.3
$EXP --methods matrpo --admm-activations 30 --beta 3 --out $OUT/K30_beta3
$EXP --methods centralized --max-kl 0.009 --jobs 1 --out $OUT/centralized_kl0.009
$EXP --methods independent --max-kl 0.009 --jobs 1 --out $OUT/independent_kl0.009
$EXP --methods matrpo --admm-activations 30 --max-kl 0.006 --out $OUT/K30_beta1_kl0.006
$EXP --methods team_advantage --out $OUT/team_advantage
