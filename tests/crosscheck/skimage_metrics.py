#!/usr/bin/env python3
"""Reference PSNR/SSIM from scikit-image, for tests/integration/image_metrics_crosscheck.rs.

Usage: skimage_metrics.py REF EST [REF EST ...]

For each pair prints one JSON line {"psnr": ..., "ssim": ...} (so a single pair prints exactly
one object). Images are read with Pillow, converted to RGB and scaled to [0, 1] by /255, then

    peak_signal_noise_ratio(ref, est, data_range=1)
    structural_similarity(ref, est, data_range=1, gaussian_weights=True, sigma=1.5,
                          use_sample_covariance=False, channel_axis=2)

PSNR of identical images is infinite and printed as null. Pass lossless files (PNG/PPM): JPEG
decoders differ slightly between Pillow and the Rust `image` crate.
"""

import json
import math
import sys
import warnings

import numpy as np
from PIL import Image
from skimage.metrics import peak_signal_noise_ratio, structural_similarity


def load(path):
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"), dtype=np.float64) / 255.0


def metrics(ref_path, est_path):
    a, b = load(ref_path), load(est_path)
    with warnings.catch_warnings():
        # Identical images: divide by zero in PSNR, giving inf.
        warnings.simplefilter("ignore", RuntimeWarning)
        psnr = float(peak_signal_noise_ratio(a, b, data_range=1))
    ssim = float(
        structural_similarity(
            a,
            b,
            data_range=1,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            channel_axis=2,
        )
    )
    finite = lambda v: v if math.isfinite(v) else None  # noqa: E731
    return {"psnr": finite(psnr), "ssim": finite(ssim)}


def main(argv):
    if len(argv) < 2 or len(argv) % 2:
        print(__doc__, file=sys.stderr)
        return 2
    for ref_path, est_path in zip(argv[0::2], argv[1::2]):
        # repr() of a float is the shortest string that round-trips: no precision is lost.
        print(json.dumps(metrics(ref_path, est_path)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
