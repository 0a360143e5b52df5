#!/usr/bin/env bash
# Issue 17: a PettingZoo env brought with --env learns above the random policy. mpe2's own
# simple_spread (shared reward, N = 3, episodes of 25 steps), 80 iterations of 80 episodes
# (2k steps), 5 seeds, MATRPO with the defaults and delta/N = 0.01 (simple_spread has no entry in
# Table I; at RunConfig's 0.003 a pilot had not moved off the random policy in 60 iterations
# of 1k steps); then the same with continuous actions. Each sweep resumes where a session
# stopped it; rerun this file (or `run.sh spread3`, `run.sh continuous` for one of them).
set -euo pipefail
cd "$(dirname "$0")/../.."
JOBS=${JOBS:-2}
sweep() {  # sweep DIR ITERATIONS ARGS...: start it, or resume it if a session already started it
    local dir=results/env_factory/$1 iterations=$2; shift 2
    if [ -f "$dir/manifest.json" ]; then .venv/bin/matrpo-experiment --resume "$dir" --jobs "$JOBS"
    else .venv/bin/matrpo-experiment --env mpe2.simple_spread_v4:parallel_env "$@" \
        --methods matrpo --max-kl 0.01 --seeds 0 1 2 3 4 --iterations "$iterations" \
        --episodes 80 --steps 25 --jobs "$JOBS" --out "$dir"; fi
}
case "${1:-all}" in
    spread3|all) sweep spread3 80 --env-kwargs '{"N": 3, "max_cycles": 25}' ;;&
    # continuous actions (Box(0, 1, (5,)) forces): Gaussian heads; at 80 iterations 3 of 5
    # seeds had left the random policy behind and 2 were still on their way, so twice as long
    continuous|all)
        CONT='{"N": 3, "max_cycles": 25, "continuous_actions": true}'
        sweep spread3_continuous 80 --env-kwargs "$CONT"
        sweep spread3_continuous_160 160 --env-kwargs "$CONT" ;;
esac
