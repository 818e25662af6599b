#!/usr/bin/env bash
# No-op tasks through real daemons: a coordinator and WORKERS worker processes of BINARY
# (SLOTS slots each, 2 unless given) on loopback run TASKS `echo` tasks; prints the tasks per second from the
# submission to the last completion. For before/after figures, give two binaries to
# farm-bench --vs, e.g.
#   farm-bench -n 5 --timeout 600 --vs 'scripts/bench_daemon_tasks.sh OLD_G2A' -- scripts/bench_daemon_tasks.sh NEW_G2A
# Both sides must be whole builds of their own (the wire version may differ between them).
set -euo pipefail
G2A=${1:?usage: bench_daemon_tasks.sh BINARY [TASKS] [WORKERS] [SLOTS]}
TASKS=${2:-600}
WORKERS=${3:-2}
SLOTS=${4:-2}
dir=$(mktemp -d)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill -9 "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$dir"
}
trap cleanup EXIT
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
endpoint="tcp/127.0.0.1:$port"
cluster="bench-$$"
export G2A_TOKEN=bench-token-123
common=(--cluster "$cluster" --connect "$endpoint")
"$G2A" coordinator --cluster "$cluster" --listen "$endpoint" --http off --store "$dir/store" >/dev/null 2>"$dir/coord.log" &
pids+=($!)
until "$G2A" status "${common[@]}" --timeout 1 >/dev/null 2>&1; do sleep 0.1; done
for i in $(seq 1 "$WORKERS"); do
    "$G2A" worker "${common[@]}" --id "w$i" --caps test --slots "$SLOTS" --data-dir "$dir/w$i" >/dev/null 2>"$dir/w$i.log" &
    pids+=($!)
done
printf 'name = "noop"\n[[stages]]\nname = "a"\nkind = "echo"\nshards = %s\nrequires = ["test"]\n' "$TASKS" >"$dir/p.toml"
start=$(date +%s.%N)
"$G2A" submit "$dir/p.toml" "${common[@]}" >/dev/null
until [ "$("$G2A" status "${common[@]}" --json | python3 -c 'import json,sys; s=json.load(sys.stdin); print(s["pipelines"][0]["counts"].get("completed", 0))')" = "$TASKS" ]; do
    sleep 0.05
done
end=$(date +%s.%N)
python3 -c "print(f'{$TASKS / ($end - $start):.0f} tasks/s ($TASKS tasks, $WORKERS workers of $SLOTS slots)')"
