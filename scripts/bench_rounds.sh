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
for r in $(seq 1 "$ROUNDS"); do
    for side in before after; do
        bin=$BEFORE
        [ "$side" = after ] && bin=$AFTER
        echo "== round $r $side"
        "$bin" bench scheduler --workers 4 --tasks "$TASKS" --blob-mib 0 --daemons 2>/dev/null | grep -E "tasks/s"
    done
    echo "== round $r ray"
    "$RAY_PYTHON" "$here/bench_ray.py" --workers 4 --tasks "$TASKS" --repeats 1 2>/dev/null | tail -1
done
