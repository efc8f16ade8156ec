"""Reference ATE/RPE numbers from evo, for tests/integration/evo_crosscheck.rs.

usage: evo_metrics.py ape|rpe REF EST --align none|se3|sim3 [--delta D --delta-unit f|m]
       evo_metrics.py stored ZIP      (stats.json of a result archive saved by evo)
Prints one JSON object with evo's statistics (rmse, mean, median, std, min, max, sse).
"""
import argparse
import json
import sys
import zipfile


def read(path):
    from evo.tools import file_interface

    if path.endswith(".csv"):
        return file_interface.read_euroc_csv_trajectory(path)
    with open(path) as f:
        first = next((l for l in f if l.strip() and not l.startswith("#")), "")
    if len(first.split()) == 12:
        return file_interface.read_kitti_poses_file(path)
    return file_interface.read_tum_trajectory_file(path)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["ape", "rpe", "stored"])
    p.add_argument("paths", nargs="+")
    p.add_argument("--align", default="sim3", choices=["none", "se3", "sim3"])
    p.add_argument("--delta", type=float, default=1.0)
    p.add_argument("--delta-unit", default="f", choices=["f", "m"])
    a = p.parse_args()
    if a.mode == "stored":
        with zipfile.ZipFile(a.paths[0]) as z:
            print(z.read("stats.json").decode())
        return
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape
    from evo.main_rpe import rpe

    ref, est = read(a.paths[0]), read(a.paths[1])
    if isinstance(ref, PoseTrajectory3D) and isinstance(est, PoseTrajectory3D):
        ref, est = sync.associate_trajectories(ref, est, 0.01)
    align = a.align != "none"
    scale = a.align == "sim3"
    rel = metrics.PoseRelation.translation_part
    if a.mode == "ape":
        res = ape(ref, est, pose_relation=rel, align=align, correct_scale=scale)
    else:
        unit = metrics.Unit.frames if a.delta_unit == "f" else metrics.Unit.meters
        res = rpe(ref, est, pose_relation=rel, delta=a.delta, delta_unit=unit,
                  align=align, correct_scale=scale)
    json.dump({k: float(v) for k, v in res.stats.items()}, sys.stdout)


if __name__ == "__main__":
    main()
