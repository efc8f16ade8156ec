#!/usr/bin/env bash
# Loop closure on a real revisit (issue 11): ICL-NUIM living room played forward then backward
# (scripts/forward_backward.py), with drift injected into the keyframes, with and without loop
# closure, run side by side (compare their wall times with each other only).
# usage: scripts/bench_loops.sh [STRIDE] [RATE] [SEED] [REFERENCE]   (defaults 1 0.05 0, and the
# dataset's own trajectory; REFERENCE e.g. scripts/references/icl_livingroom1_icp.tum, nearer
# the truth than the Open3D estimate the dataset ships; prints one line per run; record them
# in BENCHMARKS.md)
set -euo pipefail
cd "$(dirname "$0")/.."
stride=${1:-1}
rate=${2:-0.05}
seed=${3:-0}
reference=()
[ -n "${4:-}" ] && reference=(--reference "$4")
cargo build --release -q
bin=target/release/geogs
data=out/icl_fb_s$stride
scripts/forward_backward.py ../shared/data/icl_livingroom1 "$data" --stride "$stride" "${reference[@]}"
for variant in loops no_loops; do
  flags=()
  [ "$variant" = no_loops ] && flags=(--no-loop-closure)
  $bin run "$data" --preset fast --inject-drift "$rate" --seed "$seed" "${flags[@]}" --json \
    --out "out/fb_s${stride}_${variant}" >"out/fb_s${stride}_${variant}.json" \
    2>"out/fb_s${stride}_${variant}.err" &
done
wait
for variant in loops no_loops; do
  python3 - "out/fb_s${stride}_${variant}.json" "$variant" <<'PY'
import json, sys
m = json.load(open(sys.argv[1]))
s = m["stages_ms_per_keyframe"]
print(f"{sys.argv[2]:9} keyframes {m['keyframes']:3}  ATE {m['ate_rmse'] * 100:.2f} cm  "
      f"loops {m['loops']} (rejected {m['loops_rejected']}) {m['loop_edges']}  "
      f"PSNR {m['psnr']:.2f} / held-out {m['psnr_heldout']:.2f} dB  wall {m['wall_s']:.0f} s  "
      f"ms/kf detection {s['loop_detection_ms']:.0f} graph {s['pose_graph_ms']:.0f} "
      f"global {s['global_adjustment_ms']:.0f}")
PY
done
