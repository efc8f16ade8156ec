#!/usr/bin/env python3
"""Exports MegaLoc (gmberton/MegaLoc) to the ONNX model `geogs` recognises places with.

Run this on a machine that can download the weights; geogs never downloads them. Set-up:

    python -m venv megaloc-env && . megaloc-env/bin/activate
    pip install torch torchvision onnx onnxruntime
    python clients/export_megaloc_onnx.py --out models/megaloc.onnx

The model comes from torch.hub (`torch.hub.load("gmberton/MegaLoc", "get_trained_model")`: the
MegaLoc repository's code, its trained SALAD head and the DINOv2 ViT-B/14 backbone it builds on;
see that repository for the licences of code and weights before use).

The exported model has geogs' contract (checked when geogs loads it):

    input   images       float32 [B, 3, H, W]   RGB, ImageNet mean/std normalised; H and W
                                                 multiples of 14 (geogs feeds 322 x 322)
    output  descriptors  float32 [B, 8448]      L2-normalised global descriptor

B, H and W are dynamic axes. MegaLoc resizes inputs whose sides are no multiple of 14; geogs
always feeds multiples, so the export traces the path without that resize. Tracing may still
record size-dependent arithmetic as constants, so the script checks the export against PyTorch
at the export size, at another batch size and at --also-check SIZE, and fails if any disagrees.
"""

import argparse
import sys

import numpy as np
import torch

DIM = 8448
PATCH = 14
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


class Descriptors(torch.nn.Module):
    """MegaLoc with the output named and normalised as geogs expects."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, images):
        d = self.model(images)
        return torch.nn.functional.normalize(d, p=2, dim=-1)


def sample(batch, size, seed):
    rng = np.random.default_rng(seed)
    x = rng.random((batch, 3, size, size), dtype=np.float32)
    return ((x - MEAN[:, None, None]) / STD[:, None, None]).astype(np.float32)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="where to write the .onnx file")
    p.add_argument("--size", type=int, default=322, help="export side in pixels (default 322)")
    p.add_argument("--also-check", type=int, default=280, help="another side to check (default 280)")
    p.add_argument("--device", default="cpu", help="torch device for the export and check")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--atol", type=float, default=2e-3, help="largest descriptor difference allowed")
    a = p.parse_args()
    for s in (a.size, a.also_check):
        if s % PATCH:
            sys.exit(f"sides must be multiples of {PATCH}, not {s}")

    model = torch.hub.load("gmberton/MegaLoc", "get_trained_model").eval().to(a.device)
    wrapped = Descriptors(model).eval()
    x = torch.from_numpy(sample(1, a.size, 0)).to(a.device)
    with torch.no_grad():
        ref = wrapped(x)
    if tuple(ref.shape) != (1, DIM):
        sys.exit(f"MegaLoc gave descriptors of shape {tuple(ref.shape)}, not (1, {DIM})")
    torch.onnx.export(
        wrapped,
        (x,),
        a.out,
        input_names=["images"],
        output_names=["descriptors"],
        dynamic_axes={"images": {0: "B", 2: "H", 3: "W"}, "descriptors": {0: "B"}},
        opset_version=a.opset,
        do_constant_folding=True,
    )

    import onnxruntime as ort

    sess = ort.InferenceSession(a.out, providers=["CPUExecutionProvider"])
    worst = 0.0
    for batch, size, seed in [(1, a.size, 1), (3, a.size, 2), (2, a.also_check, 3)]:
        x = sample(batch, size, seed)
        with torch.no_grad():
            want = wrapped(torch.from_numpy(x).to(a.device)).cpu().numpy()
        (got,) = sess.run(None, {"images": x})
        diff = float(np.abs(got - want).max())
        worst = max(worst, diff)
        print(f"check B={batch} {size}x{size}: max |onnx - torch| = {diff:.2e}")
        if got.shape != (batch, DIM) or diff > a.atol:
            sys.exit(f"the export disagrees with PyTorch at B={batch}, {size}x{size} ({diff:.2e})")
    print(f"{a.out}: ok (worst difference {worst:.2e})")


if __name__ == "__main__":
    main()
