#!/usr/bin/env python3
"""Streams a webcam (or any OpenCV video source) to a GeoGS server, monocular.

    pip install "geogs-client[webcam]"
    python stream_webcam.py [--camera 0] [--seconds 30] [--server URL]

The server must have a VGGT model (`geogs serve --model vggt=MODEL.onnx`): a webcam has no
depth and no calibration. Frames are JPEG-encoded before sending; the stream slows to the
server's pace instead of dropping frames (back-pressure)."""

import argparse
import time

from geogs_client import Client, Frame

try:
    import cv2
except ImportError as e:  # the optional dependency
    raise SystemExit('stream_webcam.py needs OpenCV: pip install "geogs-client[webcam]"') from e


def frames(camera, seconds, fps):
    cap = cv2.VideoCapture(camera)
    if not cap.isOpened():
        raise SystemExit(f"cannot open camera {camera}")
    t0, period = time.time(), 1.0 / fps
    try:
        while time.time() - t0 < seconds:
            ok, bgr = cap.read()
            if not ok:
                break
            ok, jpg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
            if ok:
                yield Frame(image=jpg.tobytes(), timestamp=time.time() - t0)
            time.sleep(max(0.0, period - (time.time() - t0) % period))
    finally:
        cap.release()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera", default="0", help="device index or video URL/path")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--fps", type=float, default=5.0)
    ap.add_argument("--server", default="http://127.0.0.1:50051")
    ap.add_argument("--http", default=None)
    ap.add_argument("--api-key", default=None)
    a = ap.parse_args()
    cam = int(a.camera) if a.camera.isdigit() else a.camera
    with Client(a.server, api_key=a.api_key, http_url=a.http) as client:
        s = client.create_session(name="webcam", prior="vggt")
        print(f"session {s.id}")
        for r in s.stream(frames(cam, a.seconds, a.fps)):
            print(f"frame {r.sequence:4d} {r.tracking:<10} {'KEYFRAME' if r.keyframe else ''}")
        print(s.close())


if __name__ == "__main__":
    main()
