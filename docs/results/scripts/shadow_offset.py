"""How far, in pixels of a 64-pixel front image, a point's shadow falls from the point per
centimetre of its height (docs/results/trace_motions.md, "Smaller patches").

For each G seed of `reach_any_height`, the point's (x, y) at heights 7 and 18 cm, its
shadow from the scene's key light (a spot light at `light_pos`) on the table, both projected
through the front camera; the rate is the change of their distance in the image over the 11
cm. usage: python3 docs/results/scripts/shadow_offset.py [--g2a g2a] [--seeds 1000-1095]
"""

import argparse
import json
import math
import statistics as st
import subprocess

CAMERA = (0.0, -0.62, 0.75)  # sim_workers::scene::CAMERA_POS
X_AXIS = (1.0, 0.0, 0.0)  # the camera's xyaxes in scene.rs
Y_AXIS = (0.0, 0.7614, 0.6483)
FOVY_DEG = 45.0  # sim_workers::scene::CAMERA_FOVY_DEG
SIZE = 64


def unit(v):
    n = math.sqrt(sum(a * a for a in v))
    return tuple(a / n for a in v)


def project(p, x_axis, y_axis, z_axis, focal):
    d = tuple(a - b for a, b in zip(p, CAMERA))
    x, y = sum(a * b for a, b in zip(d, x_axis)), sum(a * b for a, b in zip(d, y_axis))
    depth = -sum(a * b for a, b in zip(d, z_axis))  # the camera looks along -z
    return (SIZE / 2 + focal * x / depth, SIZE / 2 - focal * y / depth)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--g2a", default="g2a")
    ap.add_argument("--seeds", default="1000-1095")
    a = ap.parse_args()
    lo, hi = (int(v) for v in a.seeds.split("-"))
    x_axis, y_axis = unit(X_AXIS), unit(Y_AXIS)
    z_axis = (
        x_axis[1] * y_axis[2] - x_axis[2] * y_axis[1],
        x_axis[2] * y_axis[0] - x_axis[0] * y_axis[2],
        x_axis[0] * y_axis[1] - x_axis[1] * y_axis[0],
    )
    focal = (SIZE / 2) / math.tan(math.radians(FOVY_DEG / 2))
    rates = []
    for seed in range(lo, hi + 1):
        out = subprocess.run(
            [a.g2a, "sim", "scene", "--task", "reach_any_height", "--level", "G", "--seed", str(seed), "--json"],
            check=True, capture_output=True, text=True,
        ).stdout
        scene = json.loads(out)
        light = scene["light_pos"]
        x, y, _ = scene["path"][-1]

        def offset(z):
            t = light[2] / (light[2] - z)
            shadow = tuple(l + t * (p - l) for l, p in zip(light, (x, y, z)))
            u = project((x, y, z), x_axis, y_axis, z_axis, focal)
            v = project(shadow, x_axis, y_axis, z_axis, focal)
            return math.hypot(u[0] - v[0], u[1] - v[1])

        rates.append((offset(0.18) - offset(0.07)) / 11.0)
    print(f"{len(rates)} seeds: pixels per centimetre of height, median {st.median(rates):.2f} "
          f"(lowest {min(rates):.2f}, highest {max(rates):.2f})")


if __name__ == "__main__":
    main()
