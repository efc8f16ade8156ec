#!/usr/bin/env bash
# Checks the project's export scripts against the upstream models, end to end, on a CPU:
#   1. builds small randomly initialised VGGT and MegaLoc models from the upstream classes at
#      the pinned commits (scripts/export_check/tiny_upstream.py);
#   2. exports them with clients/export_vggt_onnx.py and clients/export_megaloc_onnx.py as a user
#      would (unchanged; each also checks itself against PyTorch);
#   3. loads the exports in geogs (`geogs prior check … --dump`) on the embedded sample's frames
#      and compares geogs's preprocessing, raw outputs and decoded poses, intrinsics, depth,
#      confidence and descriptors with upstream PyTorch (scripts/export_check/compare.py);
#   4. checks that a window of another size gets geogs's own message naming the export size.
#
# Usage: scripts/check_exports.sh VGGT_REPO MEGALOC_REPO
#   VGGT_REPO, MEGALOC_REPO: git repositories (clones, or bare) of facebookresearch/vggt and
#   gmberton/MegaLoc that contain the pinned commits below; the sources are taken from those
#   commits with `git archive`, whatever is checked out.
# Environment: EXPORT_VENV (default target/export-check/venv; created with torch from PyPI,
#   ~6 GB, when missing), GEOGS (default target/release/geogs, built when missing).
# Not for CI (torch is gigabytes); CI keeps the tiny contract models of scripts/make_test_*.py.
# Takes ~10 minutes on 2 cores once the venv exists. Record the figures in BENCHMARKS.md.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

VGGT_COMMIT=a288dd0
MEGALOC_COMMIT=1af071c
[ $# -eq 2 ] || { sed -n 2,20p "$0"; exit 2; }
VGGT_REPO=$1
MEGALOC_REPO=$2
WORK=$ROOT/target/export-check
VENV=${EXPORT_VENV:-$WORK/venv}
GEOGS=${GEOGS:-$ROOT/target/release/geogs}
mkdir -p "$WORK"

if [ ! -x "$VENV/bin/python" ]; then
  echo "== creating $VENV (torch from PyPI)"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check torch torchvision onnx onnxscript \
    onnxruntime numpy pillow huggingface_hub safetensors einops
fi
PY=$VENV/bin/python
"$PY" -c 'import torch, onnx, onnxruntime; print("torch", torch.__version__, "onnx", onnx.__version__, "onnxruntime", onnxruntime.__version__)'

echo "== upstream sources: vggt $VGGT_COMMIT, MegaLoc $MEGALOC_COMMIT"
SRC=$WORK/src
rm -rf "$SRC" && mkdir -p "$SRC/megaloc"
git -C "$VGGT_REPO" archive "$VGGT_COMMIT" vggt | tar -x -C "$SRC"
git -C "$MEGALOC_REPO" archive "$MEGALOC_COMMIT" megaloc_model.py hubconf.py | tar -x -C "$SRC/megaloc"
export PYTHONPATH=$SRC:$SRC/megaloc

if [ ! -x "$GEOGS" ]; then
  echo "== building geogs"
  cargo build --release --quiet
fi

OUT=$WORK/out
rm -rf "$OUT" && mkdir -p "$OUT"
FR=$ROOT/tests/fixtures/icl_livingroom1_60/image
VGGT_FRAMES=("$FR/00000.jpg" "$FR/00010.jpg" "$FR/00020.jpg" "$FR/00030.jpg")
LOOP_FRAMES=("$FR/00000.jpg" "$FR/00005.jpg" "$FR/00030.jpg" "$FR/00059.jpg")

echo "== VGGT"
"$PY" scripts/export_check/tiny_upstream.py vggt "$OUT/tiny_vggt.pt"
"$PY" clients/export_vggt_onnx.py --out "$OUT/vggt.onnx" --weights "$OUT/tiny_vggt.pt" --device cpu 2> "$OUT/export_vggt.log"
"$GEOGS" prior check "$OUT/vggt.onnx" --images "${VGGT_FRAMES[@]}" --dump "$OUT/vggt_dump"
"$PY" scripts/export_check/compare.py vggt "$OUT/tiny_vggt.pt" "$OUT/vggt_dump" 2>> "$OUT/export_vggt.log"

echo "== a window of another size"
"$PY" -c 'from PIL import Image; import sys; Image.new("RGB", (640, 360), (90, 120, 30)).save(sys.argv[1])' "$OUT/wide.png"
if "$GEOGS" prior check "$OUT/vggt.onnx" --images "$OUT/wide.png" "$OUT/wide.png" > "$OUT/wide.log" 2>&1; then
  echo "FAIL: a 640x360 window ran on a model exported for 518x392"; exit 1
fi
grep -q "exported for 518x392 input" "$OUT/wide.log" && grep -q -- "--height 294" "$OUT/wide.log" \
  || { echo "FAIL: the size mismatch message:"; cat "$OUT/wide.log"; exit 1; }
echo "  refused: $(grep -o 'was exported.*' "$OUT/wide.log")"

echo "== MegaLoc"
"$PY" scripts/export_check/tiny_upstream.py megaloc "$OUT/tiny_megaloc.pt"
"$PY" clients/export_megaloc_onnx.py --out "$OUT/megaloc.onnx" --weights "$OUT/tiny_megaloc.pt" 2> "$OUT/export_megaloc.log"
"$GEOGS" prior check "$OUT/megaloc.onnx" --images "${LOOP_FRAMES[@]}" --dump "$OUT/megaloc_dump"
"$PY" scripts/export_check/compare.py megaloc "$OUT/tiny_megaloc.pt" "$OUT/megaloc_dump" 2>> "$OUT/export_megaloc.log"

echo "check_exports: both exports load in geogs and agree with PyTorch (vggt $VGGT_COMMIT, MegaLoc $MEGALOC_COMMIT)"
