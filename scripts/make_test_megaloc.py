#!/usr/bin/env python3
"""Builds a tiny ONNX model with MegaLoc's input/output contract, for the `prior::megaloc` tests.

The real MegaLoc export (DINOv2 + SALAD, ~900 MB) cannot be downloaded here, so the tests run
this stand-in. It has MegaLoc's interface: one input and one output, both float32,

  images       [B, 3, H, W]   ImageNet-normalised RGB, H and W multiples of 14 (dynamic)
  descriptors  [B, 8448]      L2-normalised

and computes a descriptor the tests can predict exactly from the normalised input: per image
[mean R, mean G, mean B, H / 1000, W / 1000, 1, 0, ..., 0] (means over the 14 x 14 patch grid,
which is the mean over all pixels), scaled to unit length. So the tests see whether the caller
resized to a multiple of 14, normalised with ImageNet's statistics, kept RGB order and NCHW
layout, and batched correctly.

--dim N gives N-dimensional descriptors (a model breaking the contract, refused at load).
--fixed H W fixes the input size and writes it into the metadata (`geogs_input_size` = "WxH"),
as real exports (clients/export_megaloc_onnx.py) do; --metadata-size H W writes only the
metadata (H and W declared dynamic though the export froze them).

Usage: make_test_megaloc.py OUT.onnx [--dim N] [--fixed H W] [--metadata-size H W] [--check]
"""

import argparse

import numpy as np
import onnx
from onnx import TensorProto, helper

DIM = 8448
OPSET = 17
# IR 8 is the oldest that carries opset 17; ONNX Runtime 1.22 reads it.
IR_VERSION = 8
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def const(name, values, dtype=np.float32):
    arr = np.asarray(values, dtype=dtype)
    return helper.make_node(
        "Constant",
        [],
        [name],
        value=helper.make_tensor(
            name + "_value", helper.np_dtype_to_tensor_dtype(arr.dtype), arr.shape, arr.flatten().tolist()
        ),
    )


def build(dim=DIM, fixed=None, metadata_size=None):
    h, w = fixed if fixed else ("H", "W")
    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, ["B", 3, h, w])
    nodes = [
        # The 14 x 14 patch grid, as the ViT sees it (fails for sizes that are no multiple).
        helper.make_node("AveragePool", ["images"], ["patches"], kernel_shape=[14, 14], strides=[14, 14]),
        helper.make_node("ReduceMean", ["patches"], ["means"], axes=[2, 3], keepdims=0),  # [B, 3]
        # H and W as floats / 1000, broadcast over the batch.
        helper.make_node("Shape", ["images"], ["shape"]),
        const("hw_start", [2], np.int64),
        const("hw_end", [4], np.int64),
        helper.make_node("Slice", ["shape", "hw_start", "hw_end"], ["hw_i"]),
        helper.make_node("Cast", ["hw_i"], ["hw_f"], to=TensorProto.FLOAT),
        const("thousand", [1000.0]),
        helper.make_node("Div", ["hw_f", "thousand"], ["hw"]),  # [2]
        # [H/1000, W/1000, 1] per image: zeros of the batch's shape plus [hw, 1].
        const("zero3", [[0.0, 0.0, 0.0]]),
        helper.make_node("Mul", ["means", "zero3"], ["zeros_b3"]),  # [B, 3]
        const("one1", [1.0]),
        helper.make_node("Concat", ["hw", "one1"], ["hw1"], axis=0),  # [3]
        helper.make_node("Add", ["zeros_b3", "hw1"], ["hw1_b"]),  # [B, 3]
        helper.make_node("Concat", ["means", "hw1_b"], ["head"], axis=1),  # [B, 6]
        const("pads", [0, 0, 0, dim - 6], np.int64),
        helper.make_node("Pad", ["head", "pads"], ["raw"]),  # [B, dim]
        helper.make_node("ReduceL2", ["raw"], ["norm"], axes=[1], keepdims=1),
        helper.make_node("Div", ["raw", "norm"], ["descriptors"]),
    ]
    out = helper.make_tensor_value_info("descriptors", TensorProto.FLOAT, ["B", dim])
    graph = helper.make_graph(nodes, "tiny_megaloc_contract", [images], [out])
    model = helper.make_model(
        graph,
        producer_name="geogs scripts/make_test_megaloc.py",
        opset_imports=[helper.make_opsetid("", OPSET)],
    )
    model.ir_version = IR_VERSION
    size = fixed or metadata_size
    if size:
        model.metadata_props.add(key="geogs_input_size", value=f"{size[1]}x{size[0]}")
    onnx.checker.check_model(model, full_check=True)
    return model


def expected(x, dim=DIM):
    """The descriptor the model gives for normalised images `x` [B, 3, H, W]."""
    b, _, h, w = x.shape
    raw = np.zeros((b, dim), np.float64)
    raw[:, :3] = x.mean(axis=(2, 3))
    raw[:, 3:6] = [h / 1000, w / 1000, 1.0]
    return raw / np.linalg.norm(raw, axis=1, keepdims=True)


def check(path, fixed=None):
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    h, w = fixed if fixed else (28, 42)
    x = ((rng.random((2, 3, h, w), dtype=np.float32) - MEAN[:, None, None]) / STD[:, None, None]).astype(
        np.float32
    )
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    (out,) = sess.run(None, {"images": x})
    np.testing.assert_allclose(out, expected(x, out.shape[1]), rtol=0, atol=1e-6)
    print(f"{path}: ok (descriptors {list(out.shape)})")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="where to write the .onnx file")
    p.add_argument("--dim", type=int, default=DIM, help=f"descriptor size (default {DIM})")
    p.add_argument("--fixed", type=int, nargs=2, metavar=("H", "W"), help="a fixed input size")
    p.add_argument("--metadata-size", type=int, nargs=2, metavar=("H", "W"), help="only say H x W in the metadata")
    p.add_argument("--check", action="store_true", help="run it with onnxruntime and verify outputs")
    a = p.parse_args()
    onnx.save(build(a.dim, a.fixed, a.metadata_size), a.out)
    if a.check:
        check(a.out, a.fixed or a.metadata_size)


if __name__ == "__main__":
    main()
