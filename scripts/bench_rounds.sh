#!/usr/bin/env bash
# Side by side on one host: ROUNDS rounds (3 unless given), each running in turn
#   BEFORE bench scheduler --workers 4 --tasks TASKS --blob-mib 0 --daemons
#   AFTER  (the same)
#   scripts/bench_ray.py --workers 4 --tasks TASKS --repeats 1   (with RAY_PYTHON, a venv's
#                                                                 python that has Ray)
# and prints each run's tasks/s lines, so a before/after table and the ratio to Ray come from
# one run. Ray's venv: python3 -m venv ~/.cache/gen2act/ray-venv &&
# ~/.cache/gen2act/ray-venv/bin/pip install 'ray==2.61.*'.
set -euo pipefail
BEFORE=${1:?usage: bench_rounds.sh BEFORE_G2A AFTER_G2A [TASKS] [ROUNDS]}
AFTER=${2:?usage: bench_rounds.sh BEFORE_G2A AFTER_G2A [TASKS] [ROUNDS]}
TASKS=${3:-2000}
ROUNDS=${4:-3}
RAY_PYTHON=${RAY_PYTHON:-$HOME/.cache/gen2act/ray-venv/bin/python}
here=$(cd "$(dirname "$0")" && pwd)
# The runs' own logs (g2a's daemons at info, Ray's start-up) go here, not to the terminal;
# a run that fails stops the script, and its error is at the end of this file.
log=$(mktemp -t bench_rounds.XXXXXX.log)
echo "the runs' logs: $log"
for r in $(seq 1 "$ROUNDS"); do
    for bin in "$BEFORE" "$AFTER"; do
        echo "== round $r $bin"
        "$bin" bench scheduler --workers 4 --tasks "$TASKS" --blob-mib 0 --daemons 2>>"$log" | grep -E "tasks/s"
    done
    echo "== round $r ray"
    "$RAY_PYTHON" "$here/bench_ray.py" --workers 4 --tasks "$TASKS" --repeats 1 2>>"$log" | tail -1
done
