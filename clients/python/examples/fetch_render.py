#!/usr/bin/env python3
"""Renders a session's map from a pose and saves it.

    python fetch_render.py SESSION_ID TOKEN [--pose tx,ty,tz,qx,qy,qz,qw | --keyframe N |
        --frame N] [--size WxH] [--depth] [--out render.png] [--http URL]

Without a pose, halfway along the trajectory. The pose is camera-to-world (TUM order)."""

import argparse

import numpy as np
from PIL import Image

from geogs_client import Client


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session_id")
    ap.add_argument("token")
    ap.add_argument("--server", default="http://127.0.0.1:50051")
    ap.add_argument("--http", default=None)
    ap.add_argument("--pose", default=None)
    ap.add_argument("--keyframe", type=int, default=None)
    ap.add_argument("--frame", type=int, default=None, help="the estimated pose of frame N")
    ap.add_argument("--size", default=None, help="WxH (default: the session's frame size)")
    ap.add_argument("--depth", action="store_true", help="depth in metres, saved as 16-bit mm")
    ap.add_argument("--out", default="render.png")
    a = ap.parse_args()

    with Client(a.server, http_url=a.http) as client:
        s = client.session(a.session_id, a.token)
        pose = None
        if a.pose:
            pose = [float(x) for x in a.pose.split(",")]
        elif a.keyframe is None:
            traj = s.trajectory()
            pose = traj.pose(a.frame if a.frame is not None else len(traj) // 2)
        w = h = None
        if a.size:
            w, h = (int(x) for x in a.size.lower().split("x"))
        out = "depth" if a.depth else "color"
        img = s.render(pose=pose, keyframe=a.keyframe, width=w, height=h, output=out)
        if a.depth:
            Image.fromarray(np.round(img * 1000).astype(np.uint16)).save(a.out)
        else:
            Image.fromarray(img).save(a.out)
        print(f"wrote {a.out} ({img.shape[1]}x{img.shape[0]})")


if __name__ == "__main__":
    main()
