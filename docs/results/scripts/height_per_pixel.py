"""How much a point's place in the front camera's image says of its height.

Draws points uniformly in the box `trace_path`'s and `reach_any_height`'s points come from
(sim_workers/src/scene.rs: x in [-0.22, 0.22], y in [-0.17, 0.18], z in TRACE_HEIGHTS =
[0.07, 0.18] m), projects them through the front camera (CAMERA_POS, the camera's xyaxes
in the scene's MJCF, CAMERA_FOVY_DEG) and, for the points that fall in one pixel, prints
the spread of their heights against the draw's own, and how much farther from the camera
the farthest of them is than the nearest (the hand's size in the image changes by that
ratio). Needs numpy. python3 docs/results/scripts/height_per_pixel.py
"""

import numpy as np

CAMERA_POS = np.array([0.0, -0.62, 0.75])
CAM_X = np.array([1.0, 0.0, 0.0])
CAM_Y = np.array([0.0, 0.7614, 0.6483])
FOVY_DEG = 45.0
BOX = ((-0.22, 0.22), (-0.17, 0.18), (0.07, 0.18))

rng = np.random.default_rng(0)
n = 400_000
p = np.stack([rng.uniform(lo, hi, n) for lo, hi in BOX], axis=1)
cam_z = np.cross(CAM_X, CAM_Y)
d = p - CAMERA_POS
u, v, w = d @ CAM_X, d @ CAM_Y, -(d @ cam_z)
dist = np.linalg.norm(d, axis=1)
prior_sd = (BOX[2][1] - BOX[2][0]) / np.sqrt(12)
for size in (64, 128):
    f = (size / 2) / np.tan(np.radians(FOVY_DEG / 2))
    col, row = np.floor(size / 2 + f * u / w).astype(int), np.floor(size / 2 - f * v / w).astype(int)
    key = col * 10_000 + row
    order = np.argsort(key)
    groups = np.split(order, np.flatnonzero(np.diff(key[order])) + 1)
    groups = [g for g in groups if len(g) >= 20]
    sd = np.median([p[g, 2].std() for g in groups])
    spread = np.median([np.ptp(p[g, 2]) for g in groups])
    ratio = np.median([dist[g].max() / dist[g].min() for g in groups])
    print(
        f"{size} px: {len(groups)} pixels; heights behind one pixel: median sd {100 * sd:.1f} cm "
        f"(the draw's {100 * prior_sd:.1f} cm), median range {100 * spread:.1f} cm; "
        f"farthest / nearest distance to the camera along one pixel's ray: median {ratio:.2f}"
    )
