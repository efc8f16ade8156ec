#!/usr/bin/env python3
"""Which of several trajectories agrees best with the images: warps frame j into frame i with
frame i's exact depth, at each trajectory's relative pose, and prints the intensity error
(RMS and mean absolute, 0–255 grey levels; occluded pixels skipped). On a synthetic sequence
the true relative pose gives the lowest error, so this ranks references without ground truth.

usage: scripts/photometric_check.py DATASET I:J[,I:J...] NAME=TRAJ.tum [NAME=TRAJ.tum ...]
DATASET as scripts/icp_reference.py's (image/, depth/ in millimetres, camera_primesense.json);
TUM timestamps are frame indices.
"""
import os
import sys

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from icp_reference import intrinsics, points  # noqa: E402


def read_tum(path):
    """Frame index → 4×4 world-from-camera."""
    out = {}
    for line in open(path):
        if line.startswith("#") or not line.strip():
            continue
        i, tx, ty, tz, x, y, z, w = (float(v) for v in line.split()[:8])
        t = np.eye(4)
        t[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
        t[:3, 3] = tx, ty, tz
        out[round(i)] = t
    return out


def bilinear(img, u, v):
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    return (
        img[v0, u0] * (1 - a) * (1 - b)
        + img[v0, u0 + 1] * a * (1 - b)
        + img[v0 + 1, u0] * (1 - a) * b
        + img[v0 + 1, u0 + 1] * a * b
    )


def warp_error(folder, names, k, i, j, t_wi, t_wj):
    """`names`: (depth, image) file names in frame order."""
    fx, fy, cx, cy = k
    dnames, inames = names
    depth = lambda n: np.array(Image.open(os.path.join(folder, "depth", n)))
    gray = lambda n: np.array(Image.open(os.path.join(folder, "image", n)).convert("L"), float)
    p = points(depth(dnames[i]), k, 1).reshape(-1, 3)
    t = np.linalg.inv(t_wj) @ t_wi
    q = p @ t[:3, :3].T + t[:3, 3]
    z = np.where(q[:, 2] > 1e-3, q[:, 2], 1)
    u, v = fx * q[:, 0] / z + cx, fy * q[:, 1] / z + cy
    dj = depth(dnames[j]).astype(float) / 1000
    h, w = dj.shape
    ok = (p[:, 2] > 0) & (q[:, 2] > 1e-3) & (u >= 0) & (u < w - 2) & (v >= 0) & (v < h - 2)
    ui, vi = np.rint(u[ok]).astype(int), np.rint(v[ok]).astype(int)
    visible = np.abs(dj[vi, ui] - q[ok, 2]) < 0.02
    r = bilinear(gray(inames[j]), u[ok][visible], v[ok][visible]) - gray(inames[i]).reshape(-1)[ok][visible]
    return np.sqrt((r**2).mean()), np.abs(r).mean()


def main():
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    folder, pairs = sys.argv[1], sys.argv[2]
    k = intrinsics(folder)
    names = tuple(sorted(os.listdir(os.path.join(folder, d))) for d in ("depth", "image"))
    trajs = [(n, read_tum(p)) for n, p in (a.split("=", 1) for a in sys.argv[3:])]
    wins = {n: 0 for n, _ in trajs}
    for pair in pairs.split(","):
        i, j = map(int, pair.split(":"))
        errs = [(n, warp_error(folder, names, k, i, j, t[i], t[j])) for n, t in trajs if i in t and j in t]
        wins[min(errs, key=lambda e: e[1][0])[0]] += 1
        print(f"{pair:>8}  " + "  ".join(f"{n}: rms {e[0]:.3f} mae {e[1]:.3f}" for n, e in errs))
    print("lowest RMS: " + ", ".join(f"{n} {c}" for n, c in wins.items()))


if __name__ == "__main__":
    main()
