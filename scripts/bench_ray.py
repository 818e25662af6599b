#!/usr/bin/env python3
"""No-op tasks on a local Ray cluster: the yardstick of `g2a bench scheduler`.

Starts Ray on this host with WORKERS CPUs (loopback only, no dashboard), then for each of
REPEATS runs: TASKS no-op remote tasks submitted at once and waited for (tasks per second),
and 200 tasks one after another (the task round trip, p50 and p99). Prints one JSON object
with every run's figures and their medians. Ray keeps no durable record of a transition.

    python3 -m venv ~/.cache/gen2act/ray-venv
    ~/.cache/gen2act/ray-venv/bin/pip install 'ray==2.61.*'
    ~/.cache/gen2act/ray-venv/bin/python scripts/bench_ray.py --workers 4 --tasks 5000

To compare with g2a, run both in one session, in turn (the host's speed moves between
hours): `farm-bench --vs` for wall times, or this and `g2a bench scheduler --json` alternately.
"""

import argparse
import json
import statistics
import sys
import time


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, default=4, help="CPUs given to Ray (its concurrent tasks)")
    p.add_argument("--tasks", type=int, default=5000, help="no-op tasks a run")
    p.add_argument("--repeats", type=int, default=3, help="runs; the figures' medians are printed too")
    a = p.parse_args()
    try:
        import ray
    except ImportError:
        print(
            "bench_ray: Ray is not installed in this Python; make a venv and `pip install 'ray==2.61.*'` "
            "(see the header of this script)",
            file=sys.stderr,
        )
        return 2
    ray.init(
        num_cpus=a.workers,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        logging_level="ERROR",
        log_to_driver=False,
    )

    @ray.remote
    def noop():
        return None

    # Warm the worker pool: the first tasks start Ray's worker processes.
    ray.get([noop.remote() for _ in range(a.workers * 50)])
    runs = []
    for _ in range(a.repeats):
        t = time.perf_counter()
        ray.get([noop.remote() for _ in range(a.tasks)])
        rate = a.tasks / (time.perf_counter() - t)
        rtts = []
        for _ in range(200):
            t = time.perf_counter()
            ray.get(noop.remote())
            rtts.append((time.perf_counter() - t) * 1e6)
        rtts.sort()
        runs.append(
            {
                "tasks_per_sec": rate,
                "task_rtt_p50_us": rtts[len(rtts) // 2],
                "task_rtt_p99_us": rtts[int(len(rtts) * 0.99) - 1],
            }
        )
    ray.shutdown()
    median = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(
        json.dumps(
            {"ray": ray.__version__, "workers": a.workers, "tasks": a.tasks, "runs": runs, "median": median}
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
