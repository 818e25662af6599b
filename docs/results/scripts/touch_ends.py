"""Where touch and press episodes ended against their target (docs/results/trace_motions.md).

For each policy and task of the named eval stages: successes, the median closest approach
(to the task's start point), the median end height of the grip centre, how many episodes
ended low enough to touch (the grip centre 6 cm or less above the table: within the trace
tolerance of a touch, and low enough to press the button, which gives at 6.7 cm), the median
miss in the table's plane (the end against the touch point, or the button's centre), and how
many ended within 3 cm of it in the plane and low, the place and the descent together.

usage: python3 docs/results/scripts/touch_ends.py --store out/store --pipeline touch-table \
           --stages eval,eval-press [--shard SHARD.json ...] [--g2a g2a]

Reads the stages as reach_ends.py does; each seed's target through `g2a sim scene --json`.
Standard library only.
"""

import math
import statistics as st

from reach_ends import g2a_json, record_args, records

LOW_CM = 6.0
NEAR_CM = 3.0
TARGETS = {"touch_table": "G", "press_button": "MTG"}


def target(g2a, task, level, seed):
    """The touch point, or the button's centre, in the table's plane, centimetres."""
    scene = g2a_json(g2a, "sim", "scene", "--task", task, "--level", level, "--seed", str(seed), "--json")
    xy = scene["path"][-1][:2] if task == "touch_table" else scene["fixtures"]["button"]
    return tuple(100.0 * v for v in xy)


def main():
    a = record_args(__doc__).parse_args()
    recs = records(a)
    first = {}
    for r in recs:
        if TARGETS.get(r["task"]) == r["level"] and r.get("end_cm"):
            first.setdefault((r["policy"], r["task"], r["seed"]), r)
    if not first:
        raise SystemExit("no touch_table episodes at G or press_button episodes at MTG in those stages")
    cache = {}
    for task in sorted({t for _, t, _ in first}):
        for pol in sorted({p for p, t, _ in first if t == task}):
            rs = [r for (p, t, _), r in sorted(first.items()) if p == pol and t == task]
            plane = []
            for r in rs:
                key = (task, r["seed"])
                if key not in cache:
                    cache[key] = target(a.g2a, task, TARGETS[task], r["seed"])
                plane.append(math.dist(cache[key], r["end_cm"][:2]))
            low = [r["end_cm"][2] <= LOW_CM for r in rs]
            print(
                f"{task} {pol}: {sum(r['success'] for r in rs)}/{len(rs)}; "
                f"closest median {st.median(r['closest_cm'] for r in rs):.1f} cm; "
                f"end height median {st.median(r['end_cm'][2] for r in rs):.1f} cm, "
                f"{sum(low)} at {LOW_CM:.0f} cm or lower; "
                f"miss in the plane median {st.median(plane):.1f} cm, "
                f"{sum(m < NEAR_CM for m in plane)} within {NEAR_CM:.0f} cm, "
                f"{sum(m < NEAR_CM and l for m, l in zip(plane, low))} within it and low"
            )


if __name__ == "__main__":
    main()
