#!/usr/bin/env bash
# Why MATRPO ends above centralized TRPO on treasure collection N = 8 (results/README.md,
# "treasure8_diagnosis"): three diagnostic references on the Fig. 2 setting and seeds, for the
# first 100 of the paper's 500 iterations, compared with the first 100 iterations of the same
# seeds' Fig. 2 runs (compare.py):
# - team_advantage: independent-TRPO agents that all step on the team advantage Σ_q Â^q from
#   their own critics, what MATRPO's consensus converges to;
# - agent_critics: centralized TRPO (one policy on every observation) stepping on that same
#   Σ_q Â^q, instead of its one critic's on the concatenated observations and team reward;
# - one_region: the agents' own-observation policies stepping on that Σ_q Â^q as one product
#   policy under centralized TRPO's one trust region (Σ_q KL_q ≤ δ), between the two above.
# Resumable: rerun this file.
set -euo pipefail
cd "$(dirname "$0")/../.."
[ -x .venv/bin/matrpo-experiment ] || make .venv/.installed
OUT=results/treasure8_diagnosis
for method in team_advantage agent_critics one_region; do
    if [ -f "$OUT/$method/manifest.json" ]; then
        .venv/bin/matrpo-experiment --resume "$OUT/$method" --jobs 1
    else
        .venv/bin/matrpo-experiment --methods "$method" --task treasure --hunters 6 --banks 2 \
            --seeds 0 1 2 3 4 --iterations 100 --episodes 100 --steps 100 --jobs 1 --out "$OUT/$method"
    fi
done
