#!/usr/bin/env bash
# The device check for a machine with a real GPU (one short run; record its output in
# BENCHMARKS.md with the machine it ran on). Needs ../shared/data beside the checkout.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
D=../shared/data
./target/release/geogs bench raster --repeats 5 --json
./target/release/geogs bench raster --repeats 5 --force-subgroups --json
# Fixed per-step costs on small cases (issue 37): the trainer's buffers created per step (the
# default) against kept across steps (`optim.keep_buffers`).
./target/release/geogs bench raster --case 64x48:500 --case 160x120:5000 --repeats 20 --json
./target/release/geogs bench raster --case 64x48:500 --case 160x120:5000 --repeats 20 --keep-buffers --json
./target/release/geogs fit "$D/single_rgbd_frames/TUM_color.png" --depth "$D/single_rgbd_frames/TUM_depth.png" \
    --depth-scale 5000 --intrinsics 525,525,319.5,239.5 --size 320x240 --iters 500 --gaussians 30000 \
    --out out/fit_tum --json
# Service latency (issue 37): RGB-D, 1 session at 10 fps and 4 at 5 fps; monocular on the
# reference prior, 1 session at 10 fps (each with the ATE next to `geogs run`).
scripts/bench_service.sh 60 10 ./target/release/geogs
PRIOR=reference SESSIONS=1 scripts/bench_service.sh 60 10 ./target/release/geogs
