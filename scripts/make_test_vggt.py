#!/usr/bin/env python3
"""Builds a tiny ONNX model with VGGT's input/output contract, for the `prior::vggt` tests.

The real VGGT-1B export is ~5 GB and its weights cannot be downloaded here, so the tests run this
stand-in instead. It has the same names, ranks and dynamic axes (S frames, H x W pixels) and
computes outputs the tests can predict exactly from the input colours:

  images      float32 [1, S, 3, H, W]   (or [S, 3, H, W] with --rank 4)
  pose_enc    float32 [1, S, 9]          per frame [m, 0, 0,  ROT m, 0, 0, 1,  FOV_H, FOV_W]
                                         (T = (m, 0, 0), quaternion XYZW unnormalised: a
                                         rotation about x of 2 atan(ROT m), fovs in radians),
                                         m = the frame's mean over channels and pixels
  depth       float32 [1, S, H, W, 1]    1 + R
  depth_conf  float32 [1, S, H, W]       1 + 2 G

Like real exports (clients/export_vggt_onnx.py), --static H W fixes the input's H and W and
writes them into the metadata (`geogs_input_size` = "WxH"), --metadata-size H W writes only the
metadata (an export whose H and W are declared dynamic though tracing froze them), and
--external stores the weights (here the constant tensors) in OUT.data beside OUT.

--bad-names renames `depth` to `depth_map`; --bad-shape gives pose_enc 7 values per frame. Both
exist so the tests can check that a model breaking the contract is rejected at load.

Usage: make_test_vggt.py OUT.onnx [--rank 4|5] [--static H W] [--metadata-size H W] [--external]
                         [--bad-names] [--bad-shape] [--check]
"""

import argparse

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

FOV_H = 0.9
FOV_W = 1.2
# The quaternion's x per unit of mean colour: rotations differ between frames of other colours,
# so that the order in which poses are composed shows.
ROT = 0.5
OPSET = 17
# IR 8 is the oldest that carries opset 17; ONNX Runtime 1.22 reads it (newer onnx packages
# default to IRs that older runtimes refuse).
IR_VERSION = 8


INITIALIZERS = []


def const(name, values, dtype=np.float32):
    """A float constant as an initializer (a "weight": what --external moves into the data file,
    no node); an integer one (axes, slice bounds) as a Constant node, as exporters keep them in
    the graph where ONNX Runtime's shape inference can read them."""
    arr = np.asarray(values, dtype=dtype)
    if arr.dtype == np.float32:
        INITIALIZERS.append(numpy_helper.from_array(arr, name))
        return None
    return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(arr, name + "_value"))


def build(rank=5, bad_names=False, bad_shape=False, static=None, metadata_size=None):
    INITIALIZERS.clear()
    nodes = []
    h, w = static if static else ("H", "W")
    if rank == 5:
        images = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, "S", 3, h, w])
        x = "images"
    elif rank == 4:
        images = helper.make_tensor_value_info("images", TensorProto.FLOAT, ["S", 3, h, w])
        nodes += [const("axis0", [0], np.int64), helper.make_node("Unsqueeze", ["images", "axis0"], ["x5"])]
        x = "x5"
    else:
        raise SystemExit(f"--rank must be 4 or 5, not {rank}")

    # pose_enc: the per-frame mean m, then [0, 0 | ROT m, 0, 0, 1 | FOV_H, FOV_W]: a mean times
    # [0, 0, ROT, 0, 0, 0, 0, 0] plus the constant tail.
    tail = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0] if bad_shape else [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, FOV_H, FOV_W]
    gain = [0.0, 0.0, ROT] + [0.0] * (len(tail) - 3)
    width = 1 + len(tail)
    nodes += [
        # One axis at a time: f32 sums over a whole 518x392x3 frame at once drift by ~1e-4.
        helper.make_node("ReduceMean", [x], ["mean_w"], axes=[4], keepdims=0),  # [1, S, 3, H]
        helper.make_node("ReduceMean", ["mean_w"], ["mean_hw"], axes=[3], keepdims=0),
        helper.make_node("ReduceMean", ["mean_hw"], ["mean"], axes=[2], keepdims=0),  # [1, S]
        const("axis2", [2], np.int64),
        helper.make_node("Unsqueeze", ["mean", "axis2"], ["mean3"]),  # [1, S, 1]
        const("gain", gain),
        const("tail", tail),
        helper.make_node("Mul", ["mean3", "gain"], ["tail_m"]),  # [1, S, len(tail)]
        helper.make_node("Add", ["tail_m", "tail"], ["tail_s"]),
        helper.make_node("Concat", ["mean3", "tail_s"], ["pose_enc"], axis=2),
    ]

    # depth = 1 + R as [1, S, H, W, 1]; depth_conf = 1 + 2 G as [1, S, H, W].
    depth_name = "depth_map" if bad_names else "depth"
    nodes += [
        const("one", [1.0]),
        const("two", [2.0]),
        const("c0", [0], np.int64),
        const("c1", [1], np.int64),
        const("c2", [2], np.int64),
        const("ax_c", [2], np.int64),
        helper.make_node("Slice", [x, "c0", "c1", "ax_c"], ["red"]),  # [1, S, 1, H, W]
        helper.make_node("Transpose", ["red"], ["red_last"], perm=[0, 1, 3, 4, 2]),
        helper.make_node("Add", ["red_last", "one"], [depth_name]),
        helper.make_node("Slice", [x, "c1", "c2", "ax_c"], ["green"]),
        helper.make_node("Squeeze", ["green", "ax_c"], ["green4"]),  # [1, S, H, W]
        helper.make_node("Mul", ["green4", "two"], ["green2"]),
        helper.make_node("Add", ["green2", "one"], ["depth_conf"]),
    ]

    outputs = [
        helper.make_tensor_value_info("pose_enc", TensorProto.FLOAT, [1, "S", width]),
        helper.make_tensor_value_info(depth_name, TensorProto.FLOAT, [1, "S", h, w, 1]),
        helper.make_tensor_value_info("depth_conf", TensorProto.FLOAT, [1, "S", h, w]),
    ]
    nodes = [n for n in nodes if n is not None]
    graph = helper.make_graph(nodes, "tiny_vggt_contract", [images], outputs, initializer=list(INITIALIZERS))
    model = helper.make_model(
        graph,
        producer_name="geogs scripts/make_test_vggt.py",
        opset_imports=[helper.make_opsetid("", OPSET)],
    )
    model.ir_version = IR_VERSION
    size = static or metadata_size
    if size:
        model.metadata_props.add(key="geogs_input_size", value=f"{size[1]}x{size[0]}")
    onnx.checker.check_model(model, full_check=True)
    return model


def check(path, rank):
    """Runs the model once with onnxruntime and compares against the formulas above."""
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    s = 2
    inputs = sess_inputs(path)
    h, w = [d if isinstance(d, int) else n for d, n in zip(inputs[-2:], (28, 42))]
    x = rng.random((1, s, 3, h, w), dtype=np.float32)
    feed = x if rank == 5 else x[0]
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    out = dict(zip(names, sess.run(None, {"images": feed})))
    pose = out["pose_enc"]
    want = np.zeros((1, s, pose.shape[-1]), np.float32)
    m = x.mean(axis=(2, 3, 4))
    want[..., 0] = m
    want[..., 1:] = np.array([0, 0, 0, 0, 0, 1, FOV_H, FOV_W][: pose.shape[-1] - 1], np.float32)
    want[..., 3] = ROT * m
    np.testing.assert_allclose(pose, want, rtol=0, atol=1e-6)
    depth = out.get("depth", out.get("depth_map"))
    np.testing.assert_allclose(depth, 1 + x[:, :, 0, :, :, None], rtol=0, atol=1e-6)
    np.testing.assert_allclose(out["depth_conf"], 1 + 2 * x[:, :, 1], rtol=0, atol=1e-6)
    print(f"{path}: ok ({', '.join(f'{k} {list(v.shape)}' for k, v in out.items())})")


def sess_inputs(path):
    import onnxruntime as ort

    return ort.InferenceSession(path, providers=["CPUExecutionProvider"]).get_inputs()[0].shape


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="where to write the .onnx file")
    p.add_argument("--rank", type=int, choices=[4, 5], default=5, help="rank of `images` (default 5)")
    p.add_argument("--bad-names", action="store_true", help="name the depth output `depth_map`")
    p.add_argument("--bad-shape", action="store_true", help="give pose_enc 7 values per frame")
    p.add_argument("--static", type=int, nargs=2, metavar=("H", "W"), help="fix H x W, as real exports")
    p.add_argument("--metadata-size", type=int, nargs=2, metavar=("H", "W"), help="only say H x W in the metadata")
    p.add_argument("--external", action="store_true", help="store the constants in OUT.data")
    p.add_argument("--check", action="store_true", help="run it with onnxruntime and verify outputs")
    a = p.parse_args()
    model = build(a.rank, a.bad_names, a.bad_shape, a.static, a.metadata_size)
    if a.external:
        import os

        data = os.path.basename(a.out) + ".data"
        onnx.save_model(model, a.out, save_as_external_data=True, all_tensors_to_one_file=True, location=data, size_threshold=0)
    else:
        onnx.save(model, a.out)
    if a.check:
        check(a.out, a.rank)


if __name__ == "__main__":
    main()
