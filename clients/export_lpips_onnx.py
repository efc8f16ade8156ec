#!/usr/bin/env python3
"""Exports LPIPS (Zhang et al. 2018, the `lpips` package: AlexNet + its learned linear layers,
version 0.1) to ONNX for `geogs run --lpips MODEL.onnx`.

The graph is `lpips.LPIPS(net="alex")(image0, image1, normalize=True)`: both images in [0, 1]
(the package maps them to [-1, 1] itself), any N, H, W:

  image0  float32 [N, 3, H, W]   in [0, 1]
  image1  float32 [N, 3, H, W]
  lpips   float32 [N]            the distance per pair (spatial mean, summed over layers)

Where the weights come from:
  (default)              the `lpips` package's linear layers and torchvision's ImageNet AlexNet
                         (torchvision downloads it on first use: needs download.pytorch.org);
  --backbone FILE.pth    the same AlexNet from a state dict already on disk (torchvision's
                         `alexnet-owt-7be5be79.pth`), for machines that cannot download;
  --random-backbone SEED a randomly initialised AlexNet (torch.manual_seed(SEED)) with the
                         package's linear layers: the same graph, for checks only (its
                         distances mean nothing perceptually).

--quantize stores the backbone's convolution weights as int8 with a per-tensor scale
(DequantizeLinear): the model is a quarter the size, and the PyTorch model is given exactly
the dequantised weights before anything is computed, so both compute the same network. It is
how the project's small test model is made (scripts/make_test_lpips.py).

--golden A.png B.png [C.png D.png ...] --golden-out FILE.json computes, with the `lpips`
package on the exported weights, the distance of each pair (after `normalize=True`), and with
ONNX Runtime the export's, and writes both: the golden values geogs's tests compare with.

Install (CPU is enough): pip install torch torchvision lpips onnx onnxruntime pillow numpy

Usage: export_lpips_onnx.py OUT.onnx [--backbone FILE.pth | --random-backbone SEED] [--quantize]
                            [--golden A.png B.png ... --golden-out FILE.json]
"""

import argparse
import importlib.metadata
import json
import sys

import numpy as np
import onnx
from onnx import helper, numpy_helper

OPSET = 17
# ONNX Runtime 1.22 (the runtime geogs loads) reads IR 8; newer exporters write newer IRs.
IR_VERSION = 8


def build_lpips(args):
    import lpips
    import torch

    random = args.random_backbone is not None or args.backbone is not None
    if args.random_backbone is not None:
        torch.manual_seed(args.random_backbone)
    # The package's own linear layers are loaded below: its `pretrained=True` path calls
    # `torch.load` with today's `weights_only=True` default, which refuses its legacy file.
    model = lpips.LPIPS(net="alex", version="0.1", pretrained=False, pnet_rand=random, verbose=False)
    load_linear_layers(model)
    if args.random_backbone is not None:
        backbone = f"random AlexNet (torch.manual_seed({args.random_backbone}))"
    elif args.backbone is not None:
        load_backbone(model, torch.load(args.backbone, map_location="cpu"))
        backbone = f"torchvision AlexNet from {args.backbone}"
    else:
        backbone = "torchvision AlexNet (ImageNet weights)"
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model, backbone


def load_linear_layers(model):
    """The `lpips` package's v0.1 AlexNet linear layers (the file it ships)."""
    import os

    import lpips
    import torch

    path = os.path.join(os.path.dirname(lpips.__file__), "weights", "v0.1", "alex.pth")
    # The package's own file (trusted), pickled before PyTorch 1.6's zip format.
    state = torch.load(path, map_location="cpu", weights_only=False)
    missing, unexpected = model.load_state_dict(state, strict=False)
    # `lins.K` are the same parameters as `linK` (a ModuleList of them): only `linK` are stored.
    lins = [k for k in state if k.startswith("lin")]
    if unexpected or len(lins) != 5 or any(k.startswith(tuple(lins)) for k in missing):
        sys.exit(f"{path}: unexpected {unexpected}, missing {missing}")


def load_backbone(model, state):
    """Copies torchvision AlexNet's `features.K.*` into the package's slices (which keep the
    features' indices as their children's names)."""
    import torch

    copied = 0
    for sl in [model.net.slice1, model.net.slice2, model.net.slice3, model.net.slice4, model.net.slice5]:
        for name, layer in sl.named_children():
            if not isinstance(layer, torch.nn.Conv2d):
                continue
            layer.weight.copy_(state[f"features.{name}.weight"])
            layer.bias.copy_(state[f"features.{name}.bias"])
            copied += 1
    if copied != 5:
        sys.exit(f"expected AlexNet's 5 convolutions in the state dict, copied {copied}")


def backbone_convs(model):
    import torch

    for sl in [model.net.slice1, model.net.slice2, model.net.slice3, model.net.slice4, model.net.slice5]:
        for layer in sl.children():
            if isinstance(layer, torch.nn.Conv2d):
                yield layer


def quantize_in_place(model):
    """Rounds each backbone convolution's weight to int8 × a per-tensor scale (float32), the
    values DequantizeLinear reproduces exactly; returns {float32 bytes of the weight: (q, s)}."""
    import torch

    table = {}
    for conv in backbone_convs(model):
        w = conv.weight.detach().numpy().astype(np.float32)
        scale = np.float32(np.abs(w).max() / 127.0)
        q = np.clip(np.round(w / scale), -127, 127).astype(np.int8)
        deq = q.astype(np.float32) * scale
        conv.weight.copy_(torch.from_numpy(deq))
        table[deq.tobytes()] = (q, scale)
    return table


def export(model, out, quant_table, backbone):
    import torch

    class Pair(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, image0, image1):
            return self.m(image0, image1, normalize=True).reshape(-1)

    pair = Pair(model).eval()
    x0 = torch.rand(1, 3, 64, 96)
    x1 = torch.rand(1, 3, 64, 96)
    axes = {0: "N", 2: "H", 3: "W"}
    torch.onnx.export(
        pair,
        (x0, x1),
        out,
        input_names=["image0", "image1"],
        output_names=["lpips"],
        dynamic_axes={"image0": axes, "image1": axes, "lpips": {0: "N"}},
        opset_version=OPSET,
        dynamo=False,
    )
    m = onnx.load(out)
    if quant_table:
        m = dequantize_initializers(m, quant_table)
    m.ir_version = IR_VERSION
    for k, v in {
        "geogs_model": "lpips",
        "lpips_net": "alex",
        "lpips_version": "0.1",
        "lpips_normalize": "true (inputs in [0, 1])",
        "lpips_backbone": backbone,
        "exporter": f"clients/export_lpips_onnx.py, torch {torch.__version__}",
    }.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, out)


def dequantize_initializers(m, table):
    """Replaces each float initializer whose bytes are a quantised weight by an int8 one and a
    DequantizeLinear node with the original name."""
    g = m.graph
    keep, nodes, replaced = [], [], 0
    for init in g.initializer:
        arr = numpy_helper.to_array(init)
        hit = table.get(arr.astype(np.float32).tobytes()) if arr.dtype == np.float32 else None
        if hit is None:
            keep.append(init)
            continue
        q, scale = hit
        keep.append(numpy_helper.from_array(q, init.name + "_q"))
        keep.append(numpy_helper.from_array(np.array(scale, dtype=np.float32), init.name + "_scale"))
        nodes.append(
            helper.make_node(
                "DequantizeLinear", [init.name + "_q", init.name + "_scale"], [init.name], name=init.name + "_dq"
            )
        )
        replaced += 1
    if replaced != len(table):
        sys.exit(f"found {replaced} of the {len(table)} quantised weights in the exported graph")
    del g.initializer[:]
    g.initializer.extend(keep)
    rest = list(g.node)
    del g.node[:]
    g.node.extend(nodes + rest)
    return m


def load_image(path):
    from PIL import Image

    a = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
    return a.transpose(2, 0, 1)[None]


def golden(model, out, images, golden_out):
    import onnxruntime as ort
    import torch

    if len(images) % 2:
        sys.exit("--golden takes pairs of images")
    sess = ort.InferenceSession(out, providers=["CPUExecutionProvider"])
    pairs = []
    for a, b in zip(images[0::2], images[1::2]):
        x0, x1 = load_image(a), load_image(b)
        if x0.shape != x1.shape:
            sys.exit(f"{a} and {b} differ in size")
        with torch.no_grad():
            ref = float(model(torch.from_numpy(x0), torch.from_numpy(x1), normalize=True).reshape(-1)[0])
        got = float(sess.run(["lpips"], {"image0": x0, "image1": x1})[0][0])
        print(f"{a} | {b}: lpips package {ref:.8f}, ONNX Runtime {got:.8f} (|diff| {abs(ref - got):.2e})")
        if abs(ref - got) > 1e-5:
            sys.exit("the export differs from the lpips package")
        pairs.append({"image0": a, "image1": b, "lpips": ref, "onnxruntime": got})
    with open(golden_out, "w") as f:
        json.dump(
            {
                "model": out,
                "lpips_package": importlib.metadata.version("lpips"),
                "torch": torch.__version__,
                "normalize": True,
                "pairs": pairs,
            },
            f,
            indent=2,
        )
        f.write("\n")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--backbone", help="torchvision AlexNet state dict (.pth)")
    src.add_argument("--random-backbone", type=int, metavar="SEED")
    p.add_argument("--quantize", action="store_true")
    p.add_argument("--golden", nargs="+", metavar="IMAGE")
    p.add_argument("--golden-out")
    args = p.parse_args()
    if bool(args.golden) != bool(args.golden_out):
        p.error("--golden and --golden-out go together")
    model, backbone = build_lpips(args)
    table = quantize_in_place(model) if args.quantize else {}
    if table:
        backbone += ", int8 weights (per-tensor scale)"
    export(model, args.out, table, backbone)
    print(f"wrote {args.out} ({backbone})")
    if args.golden:
        golden(model, args.out, args.golden, args.golden_out)


if __name__ == "__main__":
    main()
