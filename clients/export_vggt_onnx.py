#!/usr/bin/env python3
"""Exports VGGT (facebookresearch/vggt) to the ONNX model `geogs` runs as its learned prior.

Run this on a machine that can download the weights; geogs never downloads them. Set-up:

    python -m venv vggt-env && . vggt-env/bin/activate
    pip install torch torchvision onnx onnxscript onnxruntime numpy pillow \
        huggingface_hub safetensors einops        # onnxruntime-gpu to check on a GPU
    git clone https://github.com/facebookresearch/vggt && export PYTHONPATH=$PWD/vggt
    python clients/export_vggt_onnx.py --out vggt.onnx --device cuda
    geogs prior check vggt.onnx --images frame0.png frame1.png ...

(`pip install -e vggt` works too, but its pins, numpy<2 among them, fight a current torch; the
model needs only the `vggt` package on the path.) Checked here against upstream commit a288dd0.

The weights come from the Hugging Face hub (`facebook/VGGT-1B`, CC-BY-NC-4.0; the gated
`facebook/VGGT-1B-Commercial` for commercial use, after `huggingface-cli login`), or from a local
folder that `VGGT.from_pretrained` reads, or from a `.pt` file holding a whole pickled VGGT module
(how `scripts/check_exports.sh` feeds small randomly initialised models through this script).

The exported model has geogs' contract (checked when geogs loads it):

    input   images      float32 [S, 3, H, W]      RGB in [0, 1], VGGT "crop" preprocessing
    output  pose_enc    float32 [1, S, 9]         absT_quaR_FoV: T, quaternion XYZW, fov_h, fov_w
            depth       float32 [1, S, H, W, 1]   depth per pixel (the scale of the window)
            depth_conf  float32 [1, S, H, W]      confidence, 1 + exp(x) >= 1

Only S (the window's frame count) is dynamic. H and W are fixed at the export size: tracing
records VGGT's size-dependent arithmetic (DINOv2's interpolated position embedding, the DPT
head's output size, its UV grid, RoPE's position table) as constants, so a model that declared H
and W dynamic would compute wrong results at any other size. W is 518 (VGGT's crop mode) and H is
the height VGGT's preprocessing gives your frames: `round(h * 518 / w / 14) * 14`, at most 518
(392 for 4:3 frames such as 640x480, 294 for 16:9). The size is also written into the model's
metadata (`geogs_input_size` = "WxH"); geogs refuses a window of another size with a message
naming the export size.

Three things in upstream VGGT do not export as they stand, and this script patches them for the
trace only (the PyTorch model it compares against is unpatched):
  - DINOv2's position embedding is resized with antialiased bicubic interpolation
    (`aten::_upsample_bicubic2d_aa`, no ONNX symbolic) at every size but 518x518: it is computed
    once, eagerly, at the export size and the trace records that tensor;
  - the DPT head's sin/cos embedding multiplies a float32 grid by a float64 frequency vector
    (PyTorch promotes, ONNX Runtime refuses the Einsum): the product is taken in float32
    (~6e-8 from the float64 result);
  - RoPE's `torch.cartesian_prod` grid has no ONNX symbolic: an equivalent meshgrid.

The weights are ~5 GB in float32, more than protobuf's 2 GB limit: the graph is written to --out
and the weights to one external file beside it (OUT.data); keep the two together.
"""

import argparse
import os
import shutil
import sys
import tempfile
import time

import numpy as np
import torch

WIDTH = 518
PATCH = 14
# The ONNX IR version written: 8 is the oldest that carries opset 17, and every ONNX Runtime
# from 1.14 on reads it (newer onnx packages default to IRs that older runtimes refuse).
IR_VERSION = 8


def patch_rotary_positions():
    """Replaces VGGT's `torch.cartesian_prod` grid (no ONNX symbolic) with an equivalent
    meshgrid construction."""
    from vggt.layers import rope

    def positions(self, batch_size, height, width, device):
        y = torch.arange(height, device=device)
        x = torch.arange(width, device=device)
        yy, xx = torch.meshgrid(y, x, indexing="ij")
        # cartesian_prod(y, x) lists (y, x) pairs row by row: the same order.
        grid = torch.stack([yy.reshape(-1), xx.reshape(-1)], dim=-1)
        return grid.view(1, height * width, 2).expand(batch_size, -1, -1).clone()

    # The replacement must give exactly the original's positions.
    y, x = torch.arange(3), torch.arange(5)
    want = torch.cartesian_prod(y, x).view(1, 15, 2)
    got = positions(None, 1, 3, 5, "cpu")
    assert torch.equal(want, got), "meshgrid positions differ from cartesian_prod"
    original = rope.PositionGetter.__call__

    def traced(self, batch_size, height, width, device):
        if torch.jit.is_tracing():
            return positions(self, batch_size, height, width, device)
        return original(self, batch_size, height, width, device)

    rope.PositionGetter.__call__ = traced


def sincos_float32(embed_dim, pos, omega_0=100):
    """Upstream's `make_sincos_pos_embed` with the frequencies in float32."""
    assert embed_dim % 2 == 0
    omega = torch.arange(embed_dim // 2, dtype=torch.float32, device=pos.device)
    omega = 1.0 / omega_0 ** (omega / (embed_dim / 2.0))
    out = pos.reshape(-1).float()[:, None] * omega[None, :]
    return torch.cat([torch.sin(out), torch.cos(out)], dim=1)


def patch_sincos_float32():
    """The DPT head's sin/cos embedding in float32 while tracing."""
    from vggt.heads import utils

    original = utils.make_sincos_pos_embed
    # The float32 product must stay within float32 rounding of upstream's float64 one.
    pos = torch.linspace(-1.2, 1.2, 97)
    assert (original(64, pos) - sincos_float32(64, pos)).abs().max() < 1e-6, "sin/cos embedding differs"

    def sincos(embed_dim, pos, omega_0=100):
        if torch.jit.is_tracing():
            return sincos_float32(embed_dim, pos, omega_0)
        return original(embed_dim, pos, omega_0=omega_0)

    utils.make_sincos_pos_embed = sincos


def freeze_position_embedding(vggt, height, width):
    """Computes DINOv2's interpolated position embedding eagerly at height x width and has the
    trace record that tensor instead of the antialiased bicubic resize."""
    from vggt.layers import vision_transformer as vt

    original = vt.DinoVisionTransformer.interpolate_pos_encoding
    backbone = vggt.aggregator.patch_embed
    if not isinstance(backbone, vt.DinoVisionTransformer):
        return  # the "conv" patch embed has no position embedding to resize
    tokens = 1 + (height // PATCH) * (width // PATCH)
    probe = torch.zeros(1, tokens, backbone.embed_dim, device=backbone.pos_embed.device)
    with torch.no_grad():
        # DINOv2 passes the image's (H, W) as its (w, h).
        frozen = original(backbone, probe, height, width).detach().clone()

    def interpolate(self, x, w, h):
        if torch.jit.is_tracing() and self is backbone:
            if (int(w), int(h)) != (height, width) or int(x.shape[1]) != tokens:
                raise RuntimeError(f"traced at {w}x{h}, the position embedding was frozen at {height}x{width}")
            return frozen.to(x.dtype)
        return original(self, x, w, h)

    vt.DinoVisionTransformer.interpolate_pos_encoding = interpolate


def load_vggt(weights, device):
    if weights.endswith(".pt"):
        # A whole pickled module (small test models built from the upstream classes).
        model = torch.load(weights, map_location=device, weights_only=False)
    else:
        from vggt.models.vggt import VGGT

        model = VGGT.from_pretrained(weights)
    return model.to(device).eval().float()


class VggtForGeogs(torch.nn.Module):
    """VGGT with the outputs geogs reads, as a tuple in a fixed order (ONNX has no dicts)."""

    def __init__(self, vggt):
        super().__init__()
        self.vggt = vggt

    def forward(self, images):
        out = self.vggt(images)
        return out["pose_enc"], out["depth"], out["depth_conf"]


def export(model, images, path, opset):
    with torch.no_grad():
        torch.onnx.export(
            model,
            (images,),
            path,
            input_names=["images"],
            output_names=["pose_enc", "depth", "depth_conf"],
            # Only the frame count: see the module's doc for why H and W are fixed.
            dynamic_axes={"images": {0: "S"}, "pose_enc": {1: "S"}, "depth": {1: "S"}, "depth_conf": {1: "S"}},
            opset_version=opset,
            do_constant_folding=True,
            # torch >= 2.9 defaults to the torch.export-based exporter, which fails at RoPE's
            # `int(positions.max()) + 1`; the TorchScript tracer handles it.
            dynamo=False,
        )


def consolidate(tmp_path, out_path, metadata):
    """Re-saves the export as OUT + one external-data file OUT.data (the exporter writes one file
    per tensor for models over 2 GB), with geogs' metadata."""
    import onnx

    model = onnx.load(tmp_path, load_external_data=True)
    model.ir_version = IR_VERSION
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=str(value))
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
    p.add_argument(
        "--weights",
        default="facebook/VGGT-1B",
        help="hub id, local folder, or a .pt pickled VGGT module (default facebook/VGGT-1B)",
    )
    p.add_argument("--frames", type=int, default=4, help="frames in the example window traced (default 4)")
    p.add_argument(
        "--height", type=int, default=392, help="input height, a multiple of 14 up to 518 (default 392: 4:3 frames)"
    )
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cuda or cpu")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset, 17 or newer (default 17)")
    p.add_argument("--no-check", action="store_true", help="skip the comparison with onnxruntime")
    a = p.parse_args()
    if a.height % PATCH or not (PATCH <= a.height <= WIDTH):
        sys.exit(f"--height must be a multiple of {PATCH} in [{PATCH}, {WIDTH}], not {a.height}")
    if a.opset < 17:
        sys.exit("--opset must be 17 or newer")
    if a.frames < 2:
        sys.exit("--frames must be at least 2 (VGGT treats frame 0 as the reference)")

    print(f"loading {a.weights} ...")
    vggt = load_vggt(a.weights, a.device)
    model = VggtForGeogs(vggt).eval()
    patch_rotary_positions()
    patch_sincos_float32()
    freeze_position_embedding(vggt, a.height, WIDTH)

    images = torch.rand(a.frames, 3, a.height, WIDTH, device=a.device)
    out_path = os.path.abspath(a.out)
    os.makedirs(os.path.dirname(out_path), exist_ok=True)
    metadata = {
        "geogs_model": "vggt",
        "geogs_input_size": f"{WIDTH}x{a.height}",
        "geogs_preprocess": "crop",
        "geogs_weights": os.path.basename(a.weights.rstrip("/")),
        "geogs_exporter": f"clients/export_vggt_onnx.py, torch {torch.__version__}",
    }
    tmp = tempfile.mkdtemp(prefix="vggt-onnx-", dir=os.path.dirname(out_path))
    try:
        print(f"exporting (opset {a.opset}, window {a.frames}x3x{a.height}x{WIDTH}, S dynamic) ...")
        try:
            export(model, images, os.path.join(tmp, "vggt.onnx"), a.opset)
        except Exception as e:  # the exporter's own message says which operator or shape
            sys.exit(f"the export failed: {e}")
        data = consolidate(os.path.join(tmp, "vggt.onnx"), out_path, metadata)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    files = [out_path, os.path.join(os.path.dirname(out_path), data)]
    size = sum(os.path.getsize(f) for f in files if os.path.exists(f))
    print(f"wrote {out_path} and {data} ({size / 1e9:.3f} GB)")

    if a.no_check:
        return
    ok = True
    for seed, frames in enumerate(sorted({a.frames, a.frames + 1, 2 * a.frames + 1})):
        ok &= check(model, out_path, a.device, frames, a.height, WIDTH, seed=seed)
    if not ok:
        sys.exit("the export disagrees with PyTorch (see above)")
    print(f"ok: check it on your frames with `geogs prior check {a.out} --images ...`")


if __name__ == "__main__":
    main()
