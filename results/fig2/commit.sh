#!/usr/bin/env bash
# Commit what the Fig. 2 sweeps have so far: every sweep's manifest, returns.csv, commands.txt,
# kept policies (and summary and plot once complete); fig2.png, tables.md, behaviour.md and dynamics.md regenerated from them; the folders of
# finished runs taken out of the index (their rows are in returns.csv, their policies kept).
#
#   bash results/fig2/commit.sh "message"        # any time, while run.sh runs
#   bash results/fig2/commit.sh --stop "message" # end of a session: stop run.sh and any
#                                                # other fig2 sweep of this checkout, then
#                                                # commit, with the unfinished runs' folders
#
# --stop also commits the unfinished runs' folders (their checkpoints, 3-24 MB per run): a later
# session continues them from a fresh clone. Without it the index keeps the folders of the last
# session's end, a consistent older state, and the history does not grow by a copy per commit.
# A folder is added the same way if a worker is still writing: each learner keeps its last two
# checkpoints and rows.jsonl is appended after them, and the resume takes the last iteration
# that all of them have (matrpo.sweep.RunDir.resume_point).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=results/fig2
stop=0
if [ "${1:-}" = "--stop" ]; then stop=1; shift; fi
message=${1:?usage: commit.sh [--stop] MESSAGE}
here=$(pwd -P)
ours() {  # the run.sh and matrpo-experiment processes of this repository's fig2 sweeps
    for pid in $(pgrep -f "bash $OUT/run.sh|matrpo-experiment .*$OUT/" || true); do
        [ "$(readlink "/proc/$pid/cwd" 2>/dev/null)" = "$here" ] && echo "$pid"
    done
    return 0
}
if [ "$stop" = 1 ]; then
    for pid in $(ours); do  # SIGTERM to each one's process group: its pool workers too
        # the group may be gone already (an earlier pid's SIGTERM ended it)
        pgid=$(ps -o pgid= -p "$pid" 2>/dev/null | tr -d ' ' || true)
        [ -n "$pgid" ] && kill -TERM -- "-$pgid" 2>/dev/null || true
    done
    for _ in $(seq 120); do  # each run finishes its iteration's checkpoint and exits
        [ -z "$(ours)" ] && break
        sleep 1
    done
    if [ -n "$(ours)" ]; then
        echo "commit.sh: fig2 sweeps still running after 120 s: $(ours | tr '\n' ' ')" >&2
        exit 1
    fi
fi
.venv/bin/python "$OUT/fig2.py" > /dev/null
.venv/bin/python "$OUT/behaviour.py" > /dev/null
.venv/bin/python "$OUT/dynamics.py" > /dev/null
git add "$OUT/fig2.png" "$OUT/tables.md" "$OUT/behaviour.md" "$OUT/dynamics.md"
for manifest in "$OUT"/*/*/manifest.json; do
    sweep=$(dirname "$manifest")
    git add "$manifest" "$sweep/commands.txt"
    for made in returns.csv summary.txt learning_curves.png; do  # the last two once complete
        [ -f "$sweep/$made" ] && git add "$sweep/$made"
    done
    [ -d "$sweep/policies" ] && git add "$sweep/policies"
    # "name status" per run, from the manifest
    .venv/bin/python -c 'import json, sys
for r in json.load(open(sys.argv[1]))["runs"]:
    print(r["name"], r["status"])' "$manifest" | while read -r name status; do
        run="$sweep/runs/$name"
        if [ "$status" = done ]; then
            git rm -r -q --cached --ignore-unmatch "$run"
        elif [ "$stop" = 1 ] && [ -d "$run" ]; then
            # a running worker may prune a checkpoint while git reads the folder: try again
            for try in 1 2 3 4 5; do
                git add -A -f "$run" 2>/dev/null && break
                [ "$try" = 5 ] && { echo "commit.sh: cannot add $run" >&2; exit 1; }
                sleep 1
            done
        fi
    done
done
if git diff --cached --quiet; then
    echo "commit.sh: nothing new to commit"
else
    git commit -q -m "$message"
    git log --oneline -1
fi
