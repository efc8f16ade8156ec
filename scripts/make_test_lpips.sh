#!/usr/bin/env bash
# Rebuilds the LPIPS test model and its golden values (tests/fixtures/lpips/): the `lpips`
# package's network (AlexNet + its v0.1 linear layers) with a random AlexNet (seed 0, int8
# weights: 2.5 MB), exported by clients/export_lpips_onnx.py, and the distances the package
# computes on the committed image pairs. `eval::lpips` tests check geogs's figures against them.
# Needs torch, torchvision, lpips, onnx, onnxruntime (PYTHON, default python3); not run in CI.
set -euo pipefail
cd "$(dirname "$0")/../tests/fixtures/lpips"
PYTHON=${PYTHON:-python3}
"$PYTHON" ../../../clients/export_lpips_onnx.py lpips_alex_random.onnx --random-backbone 0 \
  --quantize --golden frame00.png frame10.png frame00.png frame11.png frame00.png noisy00.png \
  frame10.png frame10.png --golden-out golden.json
