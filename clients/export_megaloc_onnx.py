#!/usr/bin/env python3
"""Exports MegaLoc (gmberton/MegaLoc) to the ONNX model `geogs` recognises places with.

Run this on a machine that can download the weights; geogs never downloads them. Set-up:

    python -m venv megaloc-env && . megaloc-env/bin/activate
    pip install torch torchvision onnx onnxscript onnxruntime numpy huggingface_hub safetensors
    python clients/export_megaloc_onnx.py --out models/megaloc.onnx
    geogs prior check models/megaloc.onnx --images frame0.png frame1.png ...

The model comes from torch.hub (`torch.hub.load("gmberton/MegaLoc", "get_trained_model")`: the
MegaLoc repository's code and its trained weights on the Hugging Face hub, which is why
huggingface_hub and safetensors are needed; see that repository for the licences of code and
weights before use), or from a `.pt` file holding a whole pickled MegaLoc module (how
`scripts/check_exports.sh` feeds a randomly initialised model through this script). Checked here
against upstream commit 1af071c.

The exported model has geogs' contract (checked when geogs loads it):

    input   images       float32 [B, 3, H, W]   RGB, ImageNet mean/std normalised
    output  descriptors  float32 [B, 8448]      L2-normalised global descriptor

Only B is dynamic. H x W is fixed at the export size, because tracing freezes DINOv2's
position-embedding resize at the size it saw. Pick the size for your frames: their aspect, each
side a multiple of 14 (DINOv2's patch), as MegaLoc itself rounds them. The default 448 x 336 is
4:3 frames (640 x 480, say) at 24 patches on the short side; 16:9 frames would be 602 x 336. The
size is also written into the model's metadata (`geogs_input_size` = "WxH"); geogs resizes every
frame to it and warns when the frames' aspect differs from the export's.
"""

import argparse
import os
import sys

import numpy as np
import torch

DIM = 8448
PATCH = 14
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
# See clients/export_vggt_onnx.py: the oldest IR carrying opset 17, read by every recent runtime.
IR_VERSION = 8


class Descriptors(torch.nn.Module):
    """MegaLoc with the output named and normalised as geogs expects."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, images):
        d = self.model(images)
        return torch.nn.functional.normalize(d, p=2, dim=-1)


def sample(batch, height, width, seed):
    rng = np.random.default_rng(seed)
    x = rng.random((batch, 3, height, width), dtype=np.float32)
    return ((x - MEAN[:, None, None]) / STD[:, None, None]).astype(np.float32)


def load_megaloc(weights, device):
    if weights.endswith(".pt"):
        model = torch.load(weights, map_location=device, weights_only=False)
    else:
        model = torch.hub.load(weights, "get_trained_model")
    return model.eval().to(device)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="where to write the .onnx file")
    p.add_argument(
        "--weights",
        default="gmberton/MegaLoc",
        help="torch.hub repository, or a .pt pickled MegaLoc module (default gmberton/MegaLoc)",
    )
    p.add_argument("--width", type=int, default=448, help="input width, a multiple of 14 (default 448)")
    p.add_argument("--height", type=int, default=336, help="input height, a multiple of 14 (default 336)")
    p.add_argument("--device", default="cpu", help="torch device for the export and check")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--atol", type=float, default=2e-3, help="largest descriptor difference allowed")
    a = p.parse_args()
    for name, s in (("--width", a.width), ("--height", a.height)):
        if s % PATCH or s <= 0:
            sys.exit(f"{name} must be a positive multiple of {PATCH}, not {s}")

    wrapped = Descriptors(load_megaloc(a.weights, a.device)).eval()
    # Traced with two images: a batch of one would let `squeeze()` calls in the Sinkhorn
    # iterations drop the batch axis in the trace.
    x = torch.from_numpy(sample(2, a.height, a.width, 0)).to(a.device)
    with torch.no_grad():
        ref = wrapped(x)
        if tuple(ref.shape) != (2, DIM):
            sys.exit(f"MegaLoc gave descriptors of shape {tuple(ref.shape)}, not (2, {DIM})")
        torch.onnx.export(
            wrapped,
            (x,),
            a.out,
            input_names=["images"],
            output_names=["descriptors"],
            dynamic_axes={"images": {0: "B"}, "descriptors": {0: "B"}},
            opset_version=a.opset,
            do_constant_folding=True,
            # torch >= 2.9 defaults to the torch.export-based exporter, which specialises the
            # batch to the traced one; the TorchScript tracer keeps it dynamic.
            dynamo=False,
        )

    import onnx

    model = onnx.load(a.out)
    model.ir_version = IR_VERSION
    del model.metadata_props[:]
    for key, value in {
        "geogs_model": "megaloc",
        "geogs_input_size": f"{a.width}x{a.height}",
        "geogs_preprocess": "resize, ImageNet mean/std",
        "geogs_weights": os.path.basename(a.weights.rstrip("/")),
        "geogs_exporter": f"clients/export_megaloc_onnx.py, torch {torch.__version__}",
    }.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, a.out)
    onnx.checker.check_model(a.out)

    import onnxruntime as ort

    sess = ort.InferenceSession(a.out, providers=["CPUExecutionProvider"])
    worst = 0.0
    for batch, seed in [(1, 1), (3, 2)]:
        x = sample(batch, a.height, a.width, seed)
        with torch.no_grad():
            want = wrapped(torch.from_numpy(x).to(a.device)).cpu().numpy()
        (got,) = sess.run(None, {"images": x})
        diff = float(np.abs(got - want).max())
        worst = max(worst, diff)
        print(f"check B={batch} {a.width}x{a.height}: max |onnx - torch| = {diff:.2e}")
        if got.shape != (batch, DIM) or diff > a.atol:
            sys.exit(f"the export disagrees with PyTorch at B={batch} ({diff:.2e})")
    print(f"{a.out}: ok (worst difference {worst:.2e}); check it with `geogs prior check {a.out} --images ...`")


if __name__ == "__main__":
    main()
