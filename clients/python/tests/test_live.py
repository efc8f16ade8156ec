"""The client against a live `geogs serve` (started by the Rust test tests/integration/rest.rs, which passes
its addresses): streams the embedded sample's first frames and fetches everything back.

    GEOGS_TEST_URL=http://127.0.0.1:PORT GEOGS_TEST_SAMPLE=DIR GEOGS_TEST_FRAMES=N python test_live.py
"""

import os
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from geogs_client import Client, GeogsError, read_folder


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


def expect_error(status, f):
    try:
        f()
    except GeogsError as e:
        assert e.status == status, f"expected {status}, got {e.status}: {e.detail}"
        assert e.detail, "errors say why"
        return e
    raise AssertionError(f"expected a {status} error")


def main():
    url = os.environ["GEOGS_TEST_URL"]
    sample = Path(os.environ["GEOGS_TEST_SAMPLE"])
    n = int(os.environ["GEOGS_TEST_FRAMES"])
    client = Client(url)  # gRPC and REST on one port (`--http same`)
    assert client.healthy()

    kind, frames = read_folder(sample, limit=n)
    assert kind == "icl" and len(frames) == n
    assert frames[0].intrinsics == (262.5, 262.5, 160.25, 120.25), frames[0].intrinsics
    assert frames[0].depth[1] == 1000.0

    session = client.create_session(name="python client test")
    assert session.token not in repr(session)
    results = list(session.stream(frames, window=2))
    assert [r.sequence for r in results] == list(range(n)), [r.sequence for r in results]
    keyframes = [r.sequence for r in results if r.keyframe]
    assert keyframes and keyframes[0] == 0, keyframes
    assert all(len(r.pose) == 7 for r in results)
    # Loop closure runs (RGB-D) but a short forward stream closes no loop.
    assert all(not r.loop_closed and r.loops.corrections == 0 for r in results)
    ids = [s["session_id"] for s in client.list_sessions()]
    assert session.id in ids

    # Answered at once (the final adjustment goes on); a second close waits for it to end.
    closing = session.close(wait=False)
    assert closing["state"] in ("SESSION_STATE_CLOSING", "SESSION_STATE_CLOSED"), closing
    closed = session.close()
    assert closed["state"] == "SESSION_STATE_CLOSED" and not closed["finishable"], closed
    info = session.info()
    assert info["frames_processed"] == n and info["state"] == "closed", info
    assert info["loops"]["place_descriptor"] == "gradient-thumbnail", info
    assert closed["loops"]["accepted"] == 0, closed

    traj = session.trajectory()
    assert len(traj) == n and traj.positions.shape == (n, 3)
    assert np.allclose(np.linalg.norm(traj.quaternions_xyzw, axis=1), 1.0)
    tum = [l for l in session.trajectory_text("tum").splitlines() if not l.startswith("#")]
    assert len(tum) == n
    # Keyframes backfilled later (README, Keyframes) are in the trajectory, not in the results.
    assert len(session.trajectory(keyframes=True)) == info["keyframes"] >= len(keyframes), info

    # Keyframe 0 at its own pose, and a held-out frame at its estimated pose (4x4 matrix form).
    image0 = np.asarray(Image.open(sample / "image" / "00000.jpg").convert("RGB"))
    # The latest frame, as the viewer shows it: the last one streamed, 160 wide.
    thumb = np.asarray(session.latest_frame())
    assert thumb.shape == (120, 160, 3), thumb.shape
    last = np.asarray(Image.open(sample / "image" / f"{n - 1:05d}.jpg").convert("RGB").resize((160, 120), Image.BILINEAR))
    assert psnr(thumb, last) > 25.0, psnr(thumb, last)
    kf0 = session.render(keyframe=0)
    assert kf0.shape == (240, 320, 3) and kf0.dtype == np.uint8
    mid = (keyframes[0] + (keyframes[1] if len(keyframes) > 1 else n - 1)) // 2
    assert mid not in keyframes
    p = traj.pose(mid)
    from_quat = np.eye(4)
    x, y, z, w = p[3:]
    from_quat[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    from_quat[:3, 3] = p[:3]
    held = session.render(pose=from_quat)
    by_pose = session.render(pose=p)
    assert np.abs(held.astype(int) - by_pose.astype(int)).max() <= 1, "matrix and 7-vector poses agree"
    image_mid = np.asarray(Image.open(sample / "image" / f"{mid:05d}.jpg").convert("RGB"))
    p_kf, p_held = psnr(kf0, image0), psnr(held, image_mid)
    print(f"PSNR keyframe 0 {p_kf:.2f} dB, held-out frame {mid} {p_held:.2f} dB")
    # The image's mean colour scores ~14 dB here: these are views of the room.
    assert p_kf > 20 and p_held > 20, (p_kf, p_held)
    small = session.render(keyframe=0, width=160, height=120)
    assert small.shape == (120, 160, 3)

    depth = session.render(keyframe=0, output="depth")
    assert depth.dtype == np.float32 and depth.shape == (240, 320)
    sensor = np.asarray(Image.open(sample / "depth" / "00000.png"), dtype=np.float64) / 1000.0
    both = (depth > 0) & (sensor > 0)
    assert both.mean() > 0.5, both.mean()
    err = np.median(np.abs(depth[both] - sensor[both]))
    print(f"rendered depth of keyframe 0: median |error| {err * 100:.1f} cm over {both.mean():.0%} of pixels")
    # Measured 4.6 cm after this test's 20 steps (the room is 1-4 m away); a unit or scale
    # slip (mm for m, the working resolution's camera) is off by far more.
    assert err < 0.10, err

    with tempfile.TemporaryDirectory() as d:
        ply = session.map_ply(Path(d) / "map.ply")
        from plyfile import PlyData

        v = PlyData.read(str(ply))["vertex"]
        assert v.count == info["gaussians"], (v.count, info["gaussians"])
        for prop in ["x", "y", "z", "f_dc_0", "opacity", "scale_0", "rot_0"]:
            assert prop in v.data.dtype.names, prop
        far = Image.open(session.far_field(Path(d) / "far_field.png"))
        assert far.mode == "RGB" and far.size[0] // 2 == far.size[1], (far.mode, far.size)
        log = session.log(Path(d) / "log.mcap")
        from mcap.reader import make_reader

        with open(log, "rb") as f:
            summary = make_reader(f).get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert any("pose" in t for t in topics), topics

    expect_error(403, lambda: client.session(session.id, "0" * 64).info())
    expect_error(404, lambda: client.session("0" * 32, session.token).info())
    e = expect_error(400, lambda: session.render(pose=[0, 0, 0, 0, 0, 0, 0]))
    assert "quaternion" in e.detail
    expect_error("NOT_FOUND", lambda: list(client.session("0" * 32, "x").stream(frames[:1])))
    # The overload settings reach the server, which checks them.
    e = expect_error("INVALID_ARGUMENT", lambda: client.create_session(overload="skip_keyframes", max_held_keyframes=65))
    assert "max_held_keyframes" in e.detail, e.detail
    try:
        client.create_session(overload="drop")
        raise AssertionError("an unknown overload is refused")
    except ValueError:
        pass
    session.delete()
    expect_error(404, lambda: session.info())
    print("python client: ok")


if __name__ == "__main__":
    sys.exit(main())
