#!/usr/bin/env python3
"""Builds a dataset folder that plays an ICL-NUIM (Open3D layout) sequence forward, then
backward: frames 0, 1, ..., N-1, N-2, ..., 0 as symlinks, with the reference trajectory (.log)
re-indexed to match. A real revisit for loop-closure evaluation (issue 11):

    scripts/forward_backward.py ../shared/data/icl_livingroom1 out/icl_fb [--stride K]
    geogs run out/icl_fb --preset fast --inject-drift 0.05 --seed 0 --out out/fb_loops
    geogs run out/icl_fb --preset fast --inject-drift 0.05 --seed 0 --no-loop-closure ...

Timestamps are frame indices, so the played-back frames keep increasing ones. `--reference
FILE` (TUM with frame-index timestamps, or Open3D .log) re-indexes that trajectory instead of
the dataset's own .log (e.g. scripts/references/icl_livingroom1_icp.tum)."""
import argparse
import os
import sys


def read_log(path):
    """Open3D .log: a header line, then a 4x4 matrix, per pose."""
    lines = [l for l in open(path) if l.strip()]
    if len(lines) % 5:
        sys.exit(f"{path}: not an Open3D .log (line count {len(lines)})")
    return [lines[i : i + 5] for i in range(0, len(lines), 5)]


def read_tum_as_log(path):
    """TUM `index tx ty tz qx qy qz qw` (camera-to-world) as .log entries, by frame index."""
    entries = {}
    for line in open(path):
        if line.startswith("#") or not line.strip():
            continue
        i, tx, ty, tz, x, y, z, w = (float(v) for v in line.split()[:8])
        r = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), tx],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), ty],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), tz],
            [0.0, 0.0, 0.0, 1.0],
        ]
        matrix = [" ".join(f"{v:.9f}" for v in row) + "\n" for row in r]
        entries[round(i)] = [f"{round(i)} {round(i)} {round(i) + 1}\n"] + matrix
    return [entries[k] for k in sorted(entries)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--stride", type=int, default=1, help="use every K-th frame")
    ap.add_argument("--reference", help="trajectory to re-index instead of the dataset's .log")
    a = ap.parse_args()
    src = os.path.abspath(a.src)
    images = sorted(os.listdir(os.path.join(src, "image")))
    depths = sorted(os.listdir(os.path.join(src, "depth")))
    if len(images) != len(depths):
        sys.exit("image/ and depth/ differ in length")
    logs = [f for f in sorted(os.listdir(src)) if f.endswith(".log")]
    if a.reference:
        logs = []
        ref = a.reference
        poses = read_log(ref) if ref.endswith(".log") else read_tum_as_log(ref)
        if len(poses) != len(images):
            sys.exit(f"{ref}: {len(poses)} poses, the dataset has {len(images)} frames")
    else:
        poses = None
    for f in logs:
        p = read_log(os.path.join(src, f))
        if len(p) == len(images):
            poses = p
            break
    if poses is None:
        sys.exit(f"no .log in {src} with {len(images)} poses")
    forward = list(range(0, len(images), a.stride))
    order = forward + forward[-2::-1]
    os.makedirs(os.path.join(a.dst, "image"), exist_ok=True)
    os.makedirs(os.path.join(a.dst, "depth"), exist_ok=True)
    for f in os.listdir(src):
        if f.endswith(".json"):
            target = os.path.join(a.dst, f)
            if not os.path.lexists(target):
                os.symlink(os.path.join(src, f), target)
    with open(os.path.join(a.dst, "forward_backward_gt.log"), "w") as log:
        for out_i, src_i in enumerate(order):
            for kind, names in (("image", images), ("depth", depths)):
                ext = os.path.splitext(names[src_i])[1]
                link = os.path.join(a.dst, kind, f"{out_i:05d}{ext}")
                if os.path.lexists(link):
                    os.remove(link)
                os.symlink(os.path.join(src, kind, names[src_i]), link)
            header, *matrix = poses[src_i]
            log.write(f"{out_i} {out_i} {out_i + 1}\n")
            log.writelines(matrix)
    print(f"{a.dst}: {len(order)} frames ({len(forward)} forward, {len(order) - len(forward)} back)")


if __name__ == "__main__":
    main()
