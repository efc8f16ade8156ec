#!/usr/bin/env python3
"""Streams a folder to a GeoGS server as one session and saves what it made.

    python stream_folder.py DATASET [--server URL] [--http URL] [--out DIR] [--limit N]

DATASET is an image folder (monocular: the server needs `--model vggt=…`), an Open3D/ICL-NUIM
RGB-D folder or a TUM RGB-D sequence. The API key comes from --api-key or $GEOGS_API_KEY."""

import argparse
from pathlib import Path

from geogs_client import Client, read_folder


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--server", default="http://127.0.0.1:50051", help="gRPC address")
    ap.add_argument("--http", default=None, help="REST address (default: the gRPC one, as with --http same)")
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--preset", default="fast", choices=["fast", "paper"])
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--out", default="geogs-client-out")
    a = ap.parse_args()

    kind, frames = read_folder(a.dataset, limit=a.limit, stride=a.stride)
    prior = "vggt" if kind == "images" else "depth"
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with Client(a.server, api_key=a.api_key, http_url=a.http) as client:
        session = client.create_session(name=Path(a.dataset).name, preset=a.preset, prior=prior)
        print(f"session {session.id}: streaming {len(frames)} frames ({kind}, prior {prior})")
        for r in session.stream(frames):
            mark = "  KEYFRAME" if r.keyframe else ""
            print(f"frame {r.sequence:4d}  {r.tracking:<14} gaussians {r.gaussians:6d}  {r.processing_ms:6.0f} ms{mark}")
        print("closing (final adjustment)…", session.close()["state"])
        (out / "trajectory.txt").write_text(session.trajectory_text("tum"))
        session.map_ply(out / "map.ply")
        session.log(out / "log.mcap")
        print(f"wrote {out}/trajectory.txt, map.ply, log.mcap")


if __name__ == "__main__":
    main()
