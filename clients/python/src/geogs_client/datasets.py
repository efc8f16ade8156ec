"""Frames from folders on disk, for `Session.stream`: an image folder (monocular), an Open3D /
ICL-NUIM RGB-D folder (image/, depth/, a camera json) or a TUM RGB-D sequence (rgb.txt,
depth.txt). Images and depth PNGs are sent as their files' bytes (no re-encoding)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional, Tuple

from .client import Frame

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
# TUM's Freiburg cameras (fx, fy, cx, cy; OpenCV convention), from the dataset's page.
FREIBURG = {
    1: (517.3, 516.5, 318.6, 255.3),
    2: (520.9, 521.0, 325.1, 249.7),
    3: (535.4, 539.2, 320.1, 247.6),
}


def _images(d: Path) -> List[Path]:
    return sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)


def _open3d_camera(root: Path) -> Optional[Tuple[float, float, float, float]]:
    for p in sorted(root.glob("*.json")):
        try:
            v = json.loads(p.read_text())
        except ValueError:
            continue
        m = v.get("intrinsic_matrix") if isinstance(v, dict) else None
        if m and len(m) == 9:
            # Column-major, OpenCV convention: the service's pixel centres are at +0.5.
            return (m[0], m[4], m[6] + 0.5, m[7] + 0.5)
    return None


def _tum_list(path: Path) -> List[Tuple[float, str]]:
    out = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, name = line.split()[:2]
            out.append((float(t), name))
    return out


def read_folder(root, fps: float = 30.0, limit: Optional[int] = None, stride: int = 1) -> Tuple[str, List[Frame]]:
    """The frames of `root` and its kind (``tum``, ``icl`` or ``images``). Depth comes with the
    first two (send them to a ``depth`` session), not with a plain image folder (``vggt``)."""
    root = Path(root)
    if (root / "rgb.txt").is_file():
        kind, frames = "tum", _tum(root)
    elif (root / "image").is_dir() or (root / "color").is_dir():
        kind, frames = "icl", _icl(root, fps)
    elif root.is_dir():
        kind = "images"
        frames = [Frame(image=p.read_bytes, timestamp=i / fps) for i, p in enumerate(_images(root))]
    else:
        raise FileNotFoundError(f"{root} is not a folder")
    frames = frames[:: max(1, stride)]
    if limit is not None:
        frames = frames[:limit]
    if not frames:
        raise ValueError(f"no images in {root}")
    # Read lazily above (bound methods), load now only the frames kept.
    for f in frames:
        if callable(f.image):
            f.image = f.image()
        if isinstance(f.depth, tuple) and callable(f.depth[0]):
            f.depth = (f.depth[0](), f.depth[1])
    return kind, frames



def _icl(root: Path, fps: float) -> List[Frame]:
    colour = root / ("image" if (root / "image").is_dir() else "color")
    # As the server's reader: slambook's layout (with pose.txt) stores depth at 5000 per
    # metre, Open3D's millimetres.
    scale = 5000.0 if (root / "pose.txt").is_file() else 1000.0
    images = _images(colour)
    depths = _images(root / "depth") if (root / "depth").is_dir() else []
    if depths and len(depths) != len(images):
        raise ValueError(f"{root}: {len(images)} images but {len(depths)} depth maps")
    k = _open3d_camera(root)
    frames = []
    for i, p in enumerate(images):
        depth = (depths[i].read_bytes, scale) if depths else None
        frames.append(Frame(image=p.read_bytes, timestamp=i / fps, depth=depth, intrinsics=k if i == 0 else None))
    return frames


def _tum(root: Path) -> List[Frame]:
    rgb = _tum_list(root / "rgb.txt")
    depth = _tum_list(root / "depth.txt") if (root / "depth.txt").is_file() else []
    name = root.resolve().name
    cam = next((c for c in (1, 2, 3) if f"freiburg{c}" in name or f"fr{c}" in name), None)
    k = None
    if cam is not None:
        fx, fy, cx, cy = FREIBURG[cam]
        k = (fx, fy, cx + 0.5, cy + 0.5)
    frames = []
    j = 0
    for i, (t, name) in enumerate(rgb):
        d = None
        if depth:
            # The nearest depth in time, within TUM associate.py's 0.02 s.
            while j + 1 < len(depth) and abs(depth[j + 1][0] - t) <= abs(depth[j][0] - t):
                j += 1
            if abs(depth[j][0] - t) <= 0.02:
                d = ((root / depth[j][1]).read_bytes, 5000.0)
            else:
                continue
        frames.append(Frame(image=(root / name).read_bytes, timestamp=t, depth=d, intrinsics=k if not frames else None))
    return frames
