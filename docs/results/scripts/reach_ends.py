"""Where a reach evaluation's episodes ended against their point (docs/results/trace_motions.md).

For each policy of the named eval stages: successes, successes by the point's height, the
median closest approach, how many episodes ended within 0.3 cm of 13.1 cm (two full steps
down from the ready pose), the median end height, the slope of the end height on the point's (1 for a
policy that reads the height, 0 for one that ends at one height), and the median miss along
the camera's ray through the point and across it.

usage: python3 docs/results/scripts/reach_ends.py --store out/store --pipeline reach-point \
           --stages eval-any,eval-any-mean [--shard SHARD.json ...] [--task reach_any_height] \
           [--level G] [--g2a g2a]

It reads the stages of the pipeline's current revision from a stopped cluster's store
(`g2a status --store --json`, `g2a artifacts cat --store`), and eval shards saved earlier
with `g2a artifacts cat` (`--shard`), and each seed's point through `g2a sim scene --json`.
Standard library only.
"""

import argparse
import json
import math
import os
import statistics as st
import subprocess
import tempfile

CAMERA_CM = (0.0, -62.0, 75.0)  # sim_workers::scene::CAMERA_POS
TWO_STEPS_DOWN_CM = 13.1
NEAR_CM = 0.3
BINS_CM = [("below 10", 0.0, 10.0), ("10-15", 10.0, 15.0), ("15-18", 15.0, 100.0)]


def g2a_json(g2a, *args):
    out = subprocess.run([g2a, *args], check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def episodes(g2a, store, pipeline, stages):
    """The records of the stages' eval shards."""
    status = g2a_json(g2a, "status", pipeline, "--store", store, "--json")
    tasks = [t for p in status["pipelines"] for t in p["tasks"] if t["task"]["stage"] in stages]
    missing = sorted({t["task"]["stage"] for t in tasks if t["state"] != "completed"} | (set(stages) - {t["task"]["stage"] for t in tasks}))
    if missing:
        raise SystemExit(f"stages not completed in {store}: {', '.join(missing)}; run them first")
    recs = []
    with tempfile.TemporaryDirectory() as tmp:
        for t in tasks:
            path = os.path.join(tmp, f"{t['task']['stage']}-{t['task']['shard']}.json")
            subprocess.run([g2a, "artifacts", "cat", t["outputs"][-1], "--store", store, "--out", path],
                           check=True, capture_output=True)
            with open(path) as f:
                recs += json.load(f)["episodes"]
    return recs


def points(g2a, task, level, seeds):
    """Each seed's point, centimetres."""
    out = {}
    for s in sorted(seeds):
        scene = g2a_json(g2a, "sim", "scene", "--task", task, "--level", level, "--seed", str(s), "--json")
        out[s] = tuple(100.0 * v for v in scene["path"][-1])
    return out


def miss(point, end):
    """The end's miss along the camera's ray through the point (positive: beyond it) and across it."""
    ray = tuple(p - c for p, c in zip(point, CAMERA_CM))
    n = math.sqrt(sum(v * v for v in ray))
    u = tuple(v / n for v in ray)
    d = tuple(e - p for e, p in zip(end, point))
    along = sum(a * b for a, b in zip(d, u))
    across = math.sqrt(max(0.0, sum(v * v for v in d) - along * along))
    return along, across


def record_args(doc):
    """A parser with the options that say where the records are (a store's stages, saved shards)."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--store")
    ap.add_argument("--pipeline")
    ap.add_argument("--stages", default="", help="eval stages of the current revision, comma-separated")
    ap.add_argument("--shard", action="append", default=[], help="an eval shard's JSON (repeatable)")
    ap.add_argument("--g2a", default="g2a")
    return ap


def records(a):
    """The episode records of the parsed options' stages and shards."""
    recs = []
    if a.stages:
        if not (a.store and a.pipeline):
            raise SystemExit("--stages reads a store: give --store DIR and --pipeline NAME too")
        recs += episodes(a.g2a, a.store, a.pipeline, a.stages.split(","))
    for path in a.shard:
        with open(path) as f:
            recs += json.load(f)["episodes"]
    return recs


def main():
    ap = record_args(__doc__)
    ap.add_argument("--task", default="reach_any_height")
    ap.add_argument("--level", default="G")
    a = ap.parse_args()
    recs = records(a)
    first = {}
    for r in recs:
        first.setdefault((r["policy"], r["level"], r["task"], r["seed"]), r)
    recs = [r for r in first.values() if r["task"] == a.task and r["level"] == a.level]
    if not recs:
        raise SystemExit(f"no {a.task} episodes at {a.level} in those stages")
    pts = points(a.g2a, a.task, a.level, {r["seed"] for r in recs})
    for pol in sorted({r["policy"] for r in recs}):
        rs = [r for r in recs if r["policy"] == pol and r.get("end_cm")]
        z = [pts[r["seed"]][2] for r in rs]
        ez = [r["end_cm"][2] for r in rs]
        misses = [miss(pts[r["seed"]], r["end_cm"]) for r in rs]
        by_bin = []
        for name, lo, hi in BINS_CM:
            b = [r for r in rs if lo <= pts[r["seed"]][2] < hi]
            by_bin.append(f"{name} {sum(r['success'] for r in b)}/{len(b)}")
        slope = st.linear_regression(z, ez).slope if len(rs) > 2 else float("nan")
        print(
            f"{pol}: {sum(r['success'] for r in rs)}/{len(rs)} ({', '.join(by_bin)}); "
            f"closest median {st.median(r['closest_cm'] for r in rs):.1f} cm; "
            f"ending at {TWO_STEPS_DOWN_CM} cm {sum(abs(e - TWO_STEPS_DOWN_CM) < NEAR_CM for e in ez)}; "
            f"end height median {st.median(ez):.1f} cm, slope {slope:.2f}; "
            f"miss along the ray {st.median(abs(m[0]) for m in misses):.1f} cm, across {st.median(m[1] for m in misses):.1f} cm"
        )


if __name__ == "__main__":
    main()
