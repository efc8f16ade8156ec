#!/usr/bin/env python3
"""Compares what `geogs prior check --dump DIR` got from an ONNX export with what the upstream
PyTorch model and upstream's own pre- and post-processing give on the same frames; exits 1 when
a figure is outside its tolerance. Part of `scripts/check_exports.sh`.

Three stages, each against an independent reference:
  1. preprocessing: the tensor geogs fed vs upstream's (VGGT: `load_and_preprocess_images(mode=
     "crop")`; MegaLoc, which has none of its own: PIL bilinear resize + ImageNet normalisation);
  2. the model: geogs's raw ONNX Runtime outputs vs PyTorch on geogs's own input tensor;
  3. decoding (VGGT): poses relative to frame 0 and intrinsics vs upstream's
     `pose_encoding_to_extri_intri` (its principal point + 0.5: pixel centres), and the depth
     and confidence at the frames' resolution vs a bilinear resampling written here.
Then, for information, the end-to-end difference when PyTorch gets upstream's preprocessing.

Usage: compare.py vggt|megaloc MODEL.pt DUMP_DIR
"""

import json
import os
import sys

import numpy as np
import torch

FAILED = []


def verdict(what, value, tolerance):
    ok = value <= tolerance
    print(f"  {what:58s} {value:10.3g}  (tolerance {tolerance:g}) {'ok' if ok else 'FAIL'}")
    if not ok:
        FAILED.append(what)


def info(what, value):
    print(f"  {what:58s} {value:10.3g}  (for information)")


def load_dump(folder):
    with open(os.path.join(folder, "report.json")) as f:
        report = json.load(f)

    def tensor(name):
        t = report["tensors"][name]
        return np.fromfile(os.path.join(folder, t["file"]), "<f4").reshape(t["shape"])

    return report, tensor


def relative_max(a, b):
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-6)))


def bilinear_to_frame(plane, frame_w, frame_h, resized_h, crop_top):
    """The model-resolution map at each frame pixel centre (the inverse of VGGT's resize and crop),
    bilinear with edge clamping; NaN outside the crop."""
    h, w = plane.shape
    xs = (np.arange(frame_w) + 0.5) * (w / frame_w)
    ys = (np.arange(frame_h) + 0.5) * (resized_h / frame_h) - crop_top
    inside_y = (ys >= 0) & (ys <= h)
    fu = np.clip(xs - 0.5, 0, w - 1)
    fv = np.clip(ys - 0.5, 0, h - 1)
    u0 = np.floor(fu).astype(int)
    v0 = np.floor(fv).astype(int)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    au, av = (fu - u0)[None, :], (fv - v0)[:, None]
    out = (
        plane[np.ix_(v0, u0)] * (1 - au) * (1 - av)
        + plane[np.ix_(v0, u1)] * au * (1 - av)
        + plane[np.ix_(v1, u0)] * (1 - au) * av
        + plane[np.ix_(v1, u1)] * au * av
    )
    out[~inside_y, :] = np.nan
    return out


def vggt(model_path, folder):
    from vggt.utils.load_fn import load_and_preprocess_images
    from vggt.utils.pose_enc import pose_encoding_to_extri_intri

    report, tensor = load_dump(folder)
    model = torch.load(model_path, map_location="cpu", weights_only=False).eval()
    x = tensor("input")
    if x.ndim == 5:
        x = x[0]
    s, _, h, w = x.shape
    fw, fh = report["frame_size"]
    print(f"VGGT: {s} frames of {fw}x{fh}, model input {w}x{h}")

    print("1. preprocessing (values in [0, 1])")
    upstream = load_and_preprocess_images(report["images"], mode="crop").numpy()
    if upstream.shape != x.shape:
        verdict(f"input shape {list(x.shape)} vs upstream {list(upstream.shape)}", 1, 0)
        return
    diff = np.abs(upstream - x)
    verdict("mean |geogs - upstream| (resize filters)", float(diff.mean()), 2.0 / 255)
    verdict("99th percentile |geogs - upstream|", float(np.quantile(diff, 0.99)), 8.0 / 255)
    info("max |geogs - upstream|", float(diff.max()))

    print("2. the model: ONNX Runtime (geogs) vs PyTorch on geogs's input")
    with torch.no_grad():
        out = model(torch.from_numpy(x))
    pose_t = out["pose_enc"].numpy()
    depth_t = out["depth"].numpy()
    conf_t = out["depth_conf"].numpy()
    verdict("pose_enc max |diff|", float(np.abs(tensor("pose_enc") - pose_t).max()), 1e-3)
    verdict("depth max relative diff", relative_max(tensor("depth"), depth_t), 1e-4)
    verdict("depth_conf max relative diff", relative_max(tensor("depth_conf"), conf_t), 1e-4)

    print("3. decoding vs upstream's pose_encoding_to_extri_intri")
    # In float64, so that the comparison measures the runtimes, not float32 rounding here.
    extri, intri = pose_encoding_to_extri_intri(out["pose_enc"].double(), image_size_hw=(h, w))
    extri, intri = extri[0].double().numpy(), intri[0].double().numpy()
    to4 = lambda e: np.vstack([e, [0, 0, 0, 1]])  # noqa: E731
    first_inv = np.linalg.inv(to4(extri[0]))
    scale = max(1.0, float(np.abs(extri[:, :, 3]).max()))
    resized_h = round(fh * (w / fw) / 14) * 14
    crop_top = max(resized_h - w, 0) // 2
    rot, trans, focal, centre, frame_k = 0.0, 0.0, 0.0, 0.0, 0.0
    for i, f in enumerate(report["frames"]):
        want = to4(extri[i]) @ first_inv
        got = np.array(f["t_cw"])
        dr = want[:3, :3].T @ got[:3, :3]
        # atan2 of the axis and cosine parts: accurate for small angles, unlike arccos alone.
        axis = np.array([dr[2, 1] - dr[1, 2], dr[0, 2] - dr[2, 0], dr[1, 0] - dr[0, 1]]) / 2
        rot = max(rot, float(np.degrees(np.arctan2(np.linalg.norm(axis), (np.trace(dr) - 1) / 2))))
        trans = max(trans, float(np.abs(want[:3, 3] - got[:3, 3]).max()) / scale)
        k = f["intrinsics_model"]
        focal = max(focal, abs(k["fx"] / intri[i, 0, 0] - 1), abs(k["fy"] / intri[i, 1, 1] - 1))
        centre = max(centre, abs(k["cx"] - (intri[i, 0, 2] + 0.5)), abs(k["cy"] - (intri[i, 1, 2] + 0.5)))
        kf = f["intrinsics_frame"]
        sx, sy = w / fw, resized_h / fh
        want_f = [intri[i, 0, 0] / sx, intri[i, 1, 1] / sy, (intri[i, 0, 2] + 0.5) / sx, (intri[i, 1, 2] + 0.5 + crop_top) / sy]
        got_f = [kf["fx"], kf["fy"], kf["cx"], kf["cy"]]
        frame_k = max(frame_k, max(abs(a / b - 1) for a, b in zip(got_f, want_f)))
    verdict("relative rotation max error (degrees)", rot, 1e-2)
    verdict("relative translation max error / max |t|", trans, 1e-4)
    verdict("model-size focal lengths max relative error", focal, 1e-4)
    verdict("model-size principal point max error (pixels)", centre, 1e-3)
    verdict("frame-size intrinsics max relative error", frame_k, 1e-4)
    depth_f, conf_f = tensor("depth_frame"), tensor("depth_conf_frame")
    worst_d, worst_c = 0.0, 0.0
    for i in range(s):
        want_d = bilinear_to_frame(depth_t[0, i, :, :, 0].astype(np.float64), fw, fh, resized_h, crop_top)
        want_c = bilinear_to_frame(conf_t[0, i].astype(np.float64), fw, fh, resized_h, crop_top)
        inside = np.isfinite(want_d)
        worst_d = max(worst_d, relative_max(depth_f[i][inside], want_d[inside]))
        worst_c = max(worst_c, relative_max(conf_f[i][inside], want_c[inside]))
        if (depth_f[i][~inside] != 0).any():
            verdict(f"frame {i}: depth outside the crop not 0", 1, 0)
    verdict("frame-size depth max relative error", worst_d, 1e-4)
    verdict("frame-size confidence max relative error", worst_c, 1e-4)

    print("end to end: PyTorch on upstream's preprocessing vs geogs")
    with torch.no_grad():
        up = model(torch.from_numpy(upstream))
    info("depth median relative diff", float(np.median(np.abs(up["depth"].numpy() / tensor("depth") - 1))))
    info("pose_enc max |diff|", float(np.abs(up["pose_enc"].numpy() - tensor("pose_enc")).max()))


def megaloc(model_path, folder):
    from PIL import Image

    report, tensor = load_dump(folder)
    model = torch.load(model_path, map_location="cpu", weights_only=False).eval()
    x = tensor("input")
    n, _, h, w = x.shape
    print(f"MegaLoc: {n} frames of {report['frame_size'][0]}x{report['frame_size'][1]}, model input {w}x{h}")

    print("1. preprocessing (ImageNet-normalised values)")
    mean = np.array([0.485, 0.456, 0.406], np.float32)[:, None, None]
    std = np.array([0.229, 0.224, 0.225], np.float32)[:, None, None]
    ref = np.stack(
        [
            (np.asarray(Image.open(p).convert("RGB").resize((w, h), Image.BILINEAR), np.float32).transpose(2, 0, 1) / 255 - mean) / std
            for p in report["images"]
        ]
    )
    diff = np.abs(ref - x) * 0.226  # back to [0, 1] units (mean std)
    verdict("mean |geogs - PIL| in [0, 1] units", float(diff.mean()), 2.0 / 255)
    info("max |geogs - PIL| in [0, 1] units", float(diff.max()))

    print("2. the model: ONNX Runtime (geogs) vs PyTorch on geogs's input")
    with torch.no_grad():
        want = torch.nn.functional.normalize(model(torch.from_numpy(x)), dim=-1).numpy()
    got = tensor("descriptors")
    verdict("descriptor max |diff|", float(np.abs(got - want).max()), 1e-4)
    sims = np.array(report["similarity"])
    verdict("similarity matrix max |diff|", float(np.abs(sims - want @ want.T).max()), 1e-4)

    print("end to end: PyTorch on PIL's preprocessing vs geogs")
    with torch.no_grad():
        up = torch.nn.functional.normalize(model(torch.from_numpy(ref)), dim=-1).numpy()
    info("lowest cosine similarity of the same frame", float((up * got).sum(axis=1).min()))


def main():
    if len(sys.argv) != 4 or sys.argv[1] not in ("vggt", "megaloc"):
        sys.exit(__doc__)
    torch.manual_seed(0)
    (vggt if sys.argv[1] == "vggt" else megaloc)(sys.argv[2], sys.argv[3])
    if FAILED:
        sys.exit(f"{len(FAILED)} figure(s) outside tolerance: {', '.join(FAILED)}")
    print("all within tolerance")


if __name__ == "__main__":
    main()
