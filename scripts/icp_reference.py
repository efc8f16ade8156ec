#!/usr/bin/env python3
"""An independent reference trajectory from a synthetic sequence's exact depth.

ICL-NUIM's living room ships here with Open3D's *estimated* trajectory, not the renderer's
ground truth, so an ATE of a few millimetres against it cannot say which of two estimates is
nearer the truth. The depth maps are exact renders, though: point-to-plane ICP between them
(projective association, Gauss–Newton, coarse to fine, at the dataset's full resolution) has
no noise to fight, so its chained poses are a second reference, independent of Open3D's and
of ours. Frames are aligned to a reference frame that is replaced when their overlap falls
below `--min-overlap`, which keeps the chain short.

usage: scripts/icp_reference.py DATASET OUT.tum [--frames N] [--min-overlap F]
DATASET: a folder with depth/NNNNN.png (millimetres) and camera_primesense.json (OpenCV
convention, pixel centres at integers). OUT.tum: TUM lines `index tx ty tz qx qy qz qw`
(world from camera, world = the first frame), the same as `geogs run` writes.
Prints per-frame residuals to stderr; needs numpy and Pillow (the project venv has them).
"""
import argparse
import json
import os
import sys

import numpy as np
from PIL import Image


def intrinsics(folder):
    m = json.load(open(os.path.join(folder, "camera_primesense.json")))["intrinsic_matrix"]
    # Column-major 3×3, as Open3D writes it.
    return m[0], m[4], m[6], m[7]


def points(depth_mm, k, step):
    """Camera-space points (H', W', 3) of every `step`-th pixel, zero where depth is missing."""
    fx, fy, cx, cy = k
    z = depth_mm[::step, ::step].astype(np.float64) / 1000.0
    v, u = np.mgrid[0 : depth_mm.shape[0] : step, 0 : depth_mm.shape[1] : step]
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)


def normals(p):
    """Unit normals from central differences; zero where a neighbour is missing or far."""
    n = np.zeros_like(p)
    dx = p[1:-1, 2:] - p[1:-1, :-2]
    dy = p[2:, 1:-1] - p[:-2, 1:-1]
    c = np.cross(dx, dy)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    z = p[1:-1, 1:-1, 2:3]
    ok = (
        (norm > 0)
        & (z > 0)
        & (p[1:-1, 2:, 2:3] > 0)
        & (p[1:-1, :-2, 2:3] > 0)
        & (p[2:, 1:-1, 2:3] > 0)
        & (p[:-2, 1:-1, 2:3] > 0)
        & (np.linalg.norm(dx, axis=-1, keepdims=True) < 0.05 * z)
        & (np.linalg.norm(dy, axis=-1, keepdims=True) < 0.05 * z)
    )
    n[1:-1, 1:-1] = np.where(ok, -c / np.where(norm > 0, norm, 1), 0)
    return n


def exp_se3(xi):
    """4×4 matrix of exp([v, ω]) (left-multiplied increment)."""
    v, w = xi[:3], xi[3:]
    th = np.linalg.norm(w)
    wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        r, vm = np.eye(3) + wx, np.eye(3) + 0.5 * wx
    else:
        a, b = np.sin(th) / th, (1 - np.cos(th)) / th**2
        r = np.eye(3) + a * wx + b * wx @ wx
        vm = np.eye(3) + b * wx + (th - np.sin(th)) / th**3 * wx @ wx
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, vm @ v
    return t


def icp(target, source, k, t_ts, levels=((8, 0.05, 15), (4, 0.02, 10), (2, 0.01, 8), (1, 0.005, 6))):
    """Pose of `source` in `target`'s camera (4×4), from `t_ts`. Returns (pose, rms mm, overlap)."""
    fx, fy, cx, cy = k
    rms, overlap = float("nan"), 0.0
    for step, max_dist, iters in levels:
        pt = points(target, k, step)
        nt = normals(pt)
        ps = points(source, k, step).reshape(-1, 3)
        ps = ps[ps[:, 2] > 0]
        h, w = pt.shape[:2]
        for _ in range(iters):
            q = ps @ t_ts[:3, :3].T + t_ts[:3, 3]
            front = q[:, 2] > 1e-3
            # Target pixel centres sit at integers in the full image (OpenCV convention).
            u = np.rint((fx * q[:, 0] / np.where(front, q[:, 2], 1) + cx) / step).astype(np.int64)
            v = np.rint((fy * q[:, 1] / np.where(front, q[:, 2], 1) + cy) / step).astype(np.int64)
            inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            qi, ui, vi = q[inside], u[inside], v[inside]
            p, n = pt[vi, ui], nt[vi, ui]
            d = qi - p
            ok = (np.abs(n).sum(1) > 0) & (np.linalg.norm(d, axis=1) < max_dist)
            qi, p, n, d = qi[ok], p[ok], n[ok], d[ok]
            overlap = len(qi) / max(len(ps), 1)
            if len(qi) < 100:
                raise RuntimeError(f"ICP lost: {len(qi)} correspondences at step {step}")
            r = (n * d).sum(1)
            j = np.concatenate([n, np.cross(qi, n)], axis=1)
            xi = np.linalg.solve(j.T @ j, -j.T @ r)
            t_ts = exp_se3(xi) @ t_ts
            rms = float(np.sqrt((r**2).mean()) * 1e3)
            if np.linalg.norm(xi) < 1e-7:
                break
    return t_ts, rms, overlap


def quaternion(r):
    """(x, y, z, w) of a rotation matrix."""
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    return x, y, z, w


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--min-overlap", type=float, default=0.7)
    a = ap.parse_args()
    k = intrinsics(a.dataset)
    names = sorted(os.listdir(os.path.join(a.dataset, "depth")))[: a.frames]
    depth = lambda i: np.array(Image.open(os.path.join(a.dataset, "depth", names[i])))
    ref, ref_depth = 0, depth(0)
    t_w_ref = np.eye(4)
    t_ref_prev = np.eye(4)
    poses = [np.eye(4)]
    for i in range(1, len(names)):
        d = depth(i)
        t_ref_i, rms, overlap = icp(ref_depth, d, k, t_ref_prev)
        poses.append(t_w_ref @ t_ref_i)
        print(f"frame {i} ref {ref} rms {rms:.3f} mm overlap {overlap:.2f}", file=sys.stderr)
        if overlap < a.min_overlap:
            ref, ref_depth, t_w_ref, t_ref_prev = i, d, poses[-1], np.eye(4)
        else:
            t_ref_prev = t_ref_i
    with open(a.out, "w") as f:
        f.write("# index tx ty tz qx qy qz qw (world from camera; scripts/icp_reference.py)\n")
        for i, t in enumerate(poses):
            q = quaternion(t[:3, :3])
            f.write(f"{i} {t[0, 3]:.6f} {t[1, 3]:.6f} {t[2, 3]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


if __name__ == "__main__":
    main()
