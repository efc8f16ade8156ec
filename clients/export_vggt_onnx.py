#!/usr/bin/env python3
"""Exports VGGT (facebookresearch/vggt) to the ONNX model `geogs` runs as its learned prior.

Run this on a machine that can download the weights; geogs never downloads them. Set-up:

    python -m venv vggt-env && . vggt-env/bin/activate
    pip install torch onnx onnxruntime            # onnxruntime-gpu to check on a GPU
    pip install git+https://github.com/facebookresearch/vggt   # or a clone: pip install -e vggt
    python clients/export_vggt_onnx.py --out vggt.onnx --device cuda

The weights come from the Hugging Face hub (`facebook/VGGT-1B`, CC-BY-NC-4.0; the gated
`facebook/VGGT-1B-Commercial` for commercial use, after `huggingface-cli login`).

The exported model has geogs' contract (checked when geogs loads it):

    input   images      float32 [S, 3, H, W]      RGB in [0, 1], VGGT "crop" preprocessing
    output  pose_enc    float32 [1, S, 9]         absT_quaR_FoV: T, quaternion XYZW, fov_h, fov_w
            depth       float32 [1, S, H, W, 1]   depth per pixel (the scale of the window)
            depth_conf  float32 [1, S, H, W]      confidence, 1 + exp(x) >= 1

S, H and W are dynamic axes. H is the height VGGT's preprocessing gives the frames
(`round(h * 518 / w / 14) * 14`, at most 518; 392 for 4:3 frames such as 640x480) and W = 518.
Tracing records some size-dependent arithmetic as constants, so the script checks the export
against PyTorch at the export size, at another number of frames and, with --also-check-height,
at another height, and fails if any of them disagrees; export at your frames' H when in doubt.

The weights are ~5 GB in float32, more than protobuf's 2 GB limit: the graph is written to --out
and the weights to one external file beside it (OUT.data); keep the two together.
"""

import argparse
import inspect
import os
import shutil
import sys
import tempfile
import time

import numpy as np
import torch


def patch_rotary_positions():
    """Replaces VGGT's `torch.cartesian_prod` grid (no ONNX symbolic) and its per-size cache
    (which tracing would freeze at the export size) with an equivalent meshgrid construction."""
    from vggt.layers import rope

    def positions(self, batch_size, height, width, device):
        y = torch.arange(height, device=device)
        x = torch.arange(width, device=device)
        yy, xx = torch.meshgrid(y, x, indexing="ij")
        # cartesian_prod(y, x) lists (y, x) pairs row by row: the same order.
        grid = torch.stack([yy.reshape(-1), xx.reshape(-1)], dim=-1)
        return grid.view(1, height * width, 2).expand(batch_size, -1, -1).clone()

    rope.PositionGetter.__call__ = positions

    # The replacement must give exactly the original's positions.
    y, x = torch.arange(3), torch.arange(5)
    want = torch.cartesian_prod(y, x).view(1, 15, 2)
    got = positions(None, 1, 3, 5, "cpu")
    assert torch.equal(want, got), "meshgrid positions differ from cartesian_prod"


class VggtForGeogs(torch.nn.Module):
    """VGGT with the outputs geogs reads, as a tuple in a fixed order (ONNX has no dicts)."""

    def __init__(self, vggt):
        super().__init__()
        self.vggt = vggt

    def forward(self, images):
        out = self.vggt(images)
        return out["pose_enc"], out["depth"], out["depth_conf"]


def export(model, images, path, opset, exporter):
    names_in = ["images"]
    names_out = ["pose_enc", "depth", "depth_conf"]
    dynamic_axes = {
        "images": {0: "S", 2: "H", 3: "W"},
        "pose_enc": {1: "S"},
        "depth": {1: "S", 2: "H", 3: "W"},
        "depth_conf": {1: "S", 2: "H", 3: "W"},
    }
    kwargs = dict(
        input_names=names_in,
        output_names=names_out,
        dynamic_axes=dynamic_axes,
        opset_version=opset,
        do_constant_folding=True,
    )
    params = inspect.signature(torch.onnx.export).parameters
    if exporter == "dynamo":
        # torch.export-based; turns dynamic_axes into dynamic shapes and writes external data.
        kwargs["dynamo"] = True
        if "external_data" in params:
            kwargs["external_data"] = True
    elif "dynamo" in params:
        # torch >= 2.9 defaults to the dynamo exporter; ask for the TorchScript tracer explicitly.
        kwargs["dynamo"] = False
    with torch.no_grad():
        try:
            torch.onnx.export(model, (images,), path, **kwargs)
        except Exception as e:
            other = "dynamo" if exporter == "torchscript" else "torchscript"
            sys.exit(f"export with the {exporter} exporter failed ({e}); try --exporter {other}")


def consolidate(tmp_path, out_path):
    """Re-saves the export as OUT + one external-data file OUT.data (the exporter writes one file
    per tensor for models over 2 GB)."""
    import onnx

    model = onnx.load(tmp_path, load_external_data=True)
    data_name = os.path.basename(out_path) + ".data"
    for stale in (out_path, os.path.join(os.path.dirname(out_path) or ".", data_name)):
        if os.path.exists(stale):
            os.remove(stale)
    onnx.save_model(
        model,
        out_path,
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location=data_name,
        size_threshold=1024,
    )
    onnx.checker.check_model(out_path)  # by path: the checker reads external data itself
    return data_name


def compare(name, ref, got, atol, rtol):
    diff = np.abs(ref - got)
    bad = diff > atol + rtol * np.abs(ref)
    print(
        f"  {name:10s} shape {list(got.shape)}  max |diff| {diff.max():.3g}  "
        f"mismatched {bad.mean() * 100:.3f}%"
    )
    # A handful of outliers at depth edges is fine; systematic disagreement is not.
    return bad.mean() < 1e-3 and got.shape == ref.shape


def check(model, onnx_path, device, frames, height, width, seed):
    import onnxruntime as ort

    providers = ["CPUExecutionProvider"]
    if device.startswith("cuda") and "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    session = ort.InferenceSession(onnx_path, providers=providers)
    print(f"checking {onnx_path} with onnxruntime {ort.__version__} on {session.get_providers()[0]}")
    rng = np.random.default_rng(seed)
    x = rng.random((frames, 3, height, width), dtype=np.float32)
    with torch.no_grad():
        ref = [t.float().cpu().numpy() for t in model(torch.from_numpy(x).to(device))]
    t0 = time.time()
    got = session.run(["pose_enc", "depth", "depth_conf"], {"images": x})
    print(f"  window of {frames} frames of {width}x{height}: onnxruntime {time.time() - t0:.1f} s")
    ok = compare("pose_enc", ref[0], got[0], atol=1e-3, rtol=1e-3)
    ok &= compare("depth", ref[1], got[1], atol=1e-3, rtol=1e-2)
    ok &= compare("depth_conf", ref[2], got[2], atol=1e-2, rtol=1e-2)
    return ok


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="the .onnx to write (weights go to OUT.data beside it)")
    p.add_argument("--weights", default="facebook/VGGT-1B", help="hub id or local folder (default facebook/VGGT-1B)")
    p.add_argument("--frames", type=int, default=4, help="frames in the example window traced (default 4)")
    p.add_argument("--height", type=int, default=392, help="input height, a multiple of 14 up to 518 (default 392: 4:3 frames)")
    p.add_argument("--width", type=int, default=518, help="input width (VGGT's crop mode: 518)")
    p.add_argument("--also-check-height", type=int, help="verify the export at this height as well")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cuda or cpu (default: cuda if present)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset, 17 or newer (default 17)")
    p.add_argument(
        "--exporter",
        choices=["torchscript", "dynamo"],
        default="torchscript",
        help="torch.onnx exporter: the TorchScript tracer (default) or torch.export (newer torch)",
    )
    p.add_argument("--no-check", action="store_true", help="skip the comparison with onnxruntime")
    a = p.parse_args()
    if a.height % 14 or a.width % 14 or not (14 <= a.height <= 518) or a.width != 518:
        sys.exit("--height must be a multiple of 14 in [14, 518] and --width 518 (VGGT's crop mode)")
    if a.opset < 17:
        sys.exit("--opset must be 17 or newer")
    if a.frames < 2:
        sys.exit("--frames must be at least 2 (VGGT treats frame 0 as the reference)")

    from vggt.models.vggt import VGGT

    patch_rotary_positions()
    print(f"loading {a.weights} ...")
    vggt = VGGT.from_pretrained(a.weights).to(a.device).eval().float()
    model = VggtForGeogs(vggt).eval()

    images = torch.rand(a.frames, 3, a.height, a.width, device=a.device)
    out_path = os.path.abspath(a.out)
    os.makedirs(os.path.dirname(out_path), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="vggt-onnx-", dir=os.path.dirname(out_path))
    try:
        print(f"exporting (opset {a.opset}, window {a.frames}x3x{a.height}x{a.width}) ...")
        export(model, images, os.path.join(tmp, "vggt.onnx"), a.opset, a.exporter)
        data = consolidate(os.path.join(tmp, "vggt.onnx"), out_path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    files = [out_path, os.path.join(os.path.dirname(out_path), data)]
    size = sum(os.path.getsize(f) for f in files if os.path.exists(f))
    print(f"wrote {out_path} and {data} ({size / 1e9:.2f} GB)")

    if a.no_check:
        return
    ok = check(model, out_path, a.device, a.frames, a.height, a.width, seed=0)
    ok &= check(model, out_path, a.device, a.frames + 1, a.height, a.width, seed=1)
    if a.also_check_height:
        ok &= check(model, out_path, a.device, a.frames, a.also_check_height, a.width, seed=2)
    if not ok:
        sys.exit(
            "the export disagrees with PyTorch (see above); if only another size disagrees, "
            "export with --height set to your frames' preprocessed height"
        )
    print(f"ok: use it with `geogs run DATASET --prior vggt:{a.out}`")


if __name__ == "__main__":
    main()
