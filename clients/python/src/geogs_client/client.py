"""The typed client: sessions over gRPC (create, stream, close), results over REST (trajectory,
renders, map, log). Poses are camera-to-world, TUM order (tx, ty, tz, qx, qy, qz, qw), as in
the service's conventions (proto/geogs/v1/geogs.proto)."""

from __future__ import annotations

import http.client
import io
import json
import os
import shutil
import threading
import urllib.error
import urllib.parse
import urllib.request
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Optional, Sequence, Union

import grpc
import numpy as np
from PIL import Image

from ._proto.geogs.v1 import geogs_pb2 as pb
from ._proto.geogs.v1 import geogs_pb2_grpc as pb_grpc

# A frame's pixels: an (H, W, 3) uint8 array, a PIL image, or JPEG/PNG bytes sent as they are.
ImageLike = Union[np.ndarray, Image.Image, bytes]
# Depth: an (H, W) array in metres (0 or NaN: no measurement), or (16-bit PNG bytes, units per
# metre), e.g. a TUM depth file with 5000.
DepthLike = Union[np.ndarray, "tuple[bytes, float]"]
Intrinsics = Sequence[float]  # fx, fy, cx, cy in pixels, pixel centres at +0.5


class GeogsError(Exception):
    """A refused call: `status` is the HTTP status or the gRPC code's name; `detail` says why."""

    def __init__(self, status: Union[int, str], detail: str, title: str = ""):
        super().__init__(f"{status}: {detail}")
        self.status = status
        self.detail = detail
        self.title = title


@dataclass
class Frame:
    image: ImageLike
    timestamp: float
    depth: Optional[DepthLike] = None
    intrinsics: Optional[Intrinsics] = None


@dataclass
class FrameResult:
    sequence: int
    timestamp: float
    index: int
    # Camera-to-world (tx, ty, tz, qx, qy, qz, qw) as estimated when the frame was processed.
    pose: tuple
    keyframe: bool
    tracking: str
    gaussians: int
    queue_depth: int
    dropped: int
    processing_ms: float
    map_full: bool
    # Loop closure so far (zero when off) and whether this keyframe closed a loop (poses and
    # map corrected: fetch the trajectory again) and how long that held up the session (ms).
    loops: "LoopClosure" = None
    loop_closed: bool = False
    loop_correction_ms: float = 0.0
    # RGB-D sessions map behind tracking: keyframe poses mapping revised since the previous
    # result, as {keyframe frame index: camera-to-world 7-tuple}; this frame's pose follows
    # keyframe `anchor_index` (see `follow`); keyframes waiting for the mapper after it.
    # Under overload "skip_keyframes": keyframes held for mapping after this frame, and the
    # held ones that became keyframes here (frame indices: the frames from each on, answered
    # before, follow it from now).
    keyframes_updated: dict = field(default_factory=dict)
    anchor_index: int = 0
    mapping_lag: int = 0
    keyframes_skipped: int = 0
    keyframes_held: int = 0
    keyframes_from_held: list = field(default_factory=list)


def follow(pose, anchor_before, anchor_after) -> tuple:
    """A frame's camera-to-world pose after its anchor keyframe moved from ``anchor_before``
    to ``anchor_after`` (all 7-tuples ``tx ty tz qx qy qz qw``): the frame keeps its pose
    relative to the keyframe (``FrameResult.anchor_index``, proto ``KeyframesUpdated``)."""
    m = _matrix(anchor_after) @ np.linalg.inv(_matrix(anchor_before)) @ _matrix(pose)
    return _pose7(m)


def _matrix(pose7) -> np.ndarray:
    tx, ty, tz, qx, qy, qz, qw = pose7
    x, y, z, w = qx, qy, qz, qw
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = [tx, ty, tz]
    return m


@dataclass
class LoopClosure:
    found: int = 0  # candidates verified
    accepted: int = 0  # loops in the pose graph
    rejected: int = 0  # failed verification or rejected by the graph
    corrections: int = 0
    max_correction_ms: float = 0.0


@dataclass
class Trajectory:
    timestamps: np.ndarray  # (N,)
    positions: np.ndarray  # (N, 3) camera centres in the world frame
    quaternions_xyzw: np.ndarray  # (N, 4) camera-to-world rotations

    def __len__(self) -> int:
        return len(self.timestamps)

    def pose(self, i: int) -> tuple:
        """Frame `i` as (tx, ty, tz, qx, qy, qz, qw), what `render(pose=…)` takes."""
        return tuple(self.positions[i]) + tuple(self.quaternions_xyzw[i])


def _rpc_error(e: grpc.RpcError) -> GeogsError:
    return GeogsError(e.code().name, e.details() or "")


class Client:
    """One GeoGS server.

    `url` is the gRPC address (``http://host:50051`` or ``host:50051``); REST is at `http_url`,
    or at `url` too when the server shares the port (``geogs serve --http same``). `api_key`
    defaults to ``$GEOGS_API_KEY``; it is sent as ``Authorization: Bearer`` where the server
    asks for it (creating and listing sessions).
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:50051",
        api_key: Optional[str] = None,
        http_url: Optional[str] = None,
        max_message_bytes: int = 64 << 20,
    ):
        target = url.split("://", 1)[-1].rstrip("/")
        self.http_url = (http_url or ("http://" + target)).rstrip("/")
        self.api_key = api_key if api_key is not None else os.environ.get("GEOGS_API_KEY") or None
        self._channel = grpc.insecure_channel(
            target,
            options=[
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes),
            ],
        )
        self._stub = pb_grpc.ReconstructionStub(self._channel)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _key_metadata(self):
        return [("authorization", f"Bearer {self.api_key}")] if self.api_key else []

    def create_session(
        self,
        name: str = "",
        preset: str = "fast",
        prior: str = "depth",
        intrinsics: Optional[Intrinsics] = None,
        size: Optional[tuple] = None,
        request_id: Optional[str] = None,
        overload: Optional[str] = None,
        max_pending_keyframes: int = 0,
        max_held_keyframes: int = 0,
    ) -> "Session":
        """A new session. `prior`: ``depth`` (RGB-D), ``vggt`` (uncalibrated monocular, needs a
        server with a VGGT model) or ``reference`` (monocular on the evaluation-only reference
        prior of a server started with ``--reference-prior``); `preset`: ``fast`` or ``paper``.
        `request_id` makes the call idempotent (random by default); it returns the token, so
        keep it secret. Sessions map behind tracking: `overload` (``skip_keyframes``, the
        server's default, or ``block``) says what happens past `max_pending_keyframes`
        keyframes waiting for the mapper, `max_held_keyframes` how many ``skip_keyframes``
        holds (0: the server's)."""
        presets = {"fast": pb.PRESET_FAST, "paper": pb.PRESET_PAPER}
        priors = {"depth": pb.PRIOR_DEPTH_SENSOR, "vggt": pb.PRIOR_VGGT, "reference": pb.PRIOR_REFERENCE}
        overloads = {None: pb.OVERLOAD_UNSPECIFIED, "block": pb.OVERLOAD_BLOCK, "skip_keyframes": pb.OVERLOAD_SKIP_KEYFRAMES}
        if preset not in presets:
            raise ValueError(f"preset must be one of {sorted(presets)}, got {preset!r}")
        if prior not in priors:
            raise ValueError(f"prior must be one of {sorted(priors)}, got {prior!r}")
        if overload not in overloads:
            raise ValueError(f"overload must be 'block' or 'skip_keyframes', got {overload!r}")
        req = pb.CreateSessionRequest(
            request_id=request_id or uuid.uuid4().hex + uuid.uuid4().hex,
            prior=priors[prior],
            preset=presets[preset],
            name=name,
            overload=overloads[overload],
            max_pending_keyframes=max_pending_keyframes,
            max_held_keyframes=max_held_keyframes,
        )
        if intrinsics is not None:
            if size is None:
                raise ValueError("intrinsics need the image size: pass size=(width, height)")
            req.intrinsics.CopyFrom(_intrinsics(intrinsics, size))
        try:
            r = self._stub.CreateSession(req, metadata=self._key_metadata())
        except grpc.RpcError as e:
            raise _rpc_error(e) from None
        return Session(self, r.session_id, r.session_token)

    def session(self, session_id: str, token: str) -> "Session":
        """An existing session (e.g. to stream more frames after a reconnect)."""
        return Session(self, session_id, token)

    def list_sessions(self) -> list:
        """Every session the server lists (REST, all pages), as dicts."""
        out, page = [], ""
        while True:
            q = urllib.parse.urlencode({"page_token": page} if page else {})
            v = json.loads(self._http("GET", "/v1/sessions" + ("?" + q if q else ""), self.api_key).read())
            out.extend(v["sessions"])
            page = v.get("next_page_token") or ""
            if not page:
                return out

    def healthy(self) -> bool:
        try:
            with self._http("GET", "/healthz", None) as r:
                return r.status == 200
        except (GeogsError, OSError, http.client.HTTPException):
            return False

    def _http(self, method: str, path: str, secret: Optional[str], accept: Optional[str] = None):
        req = urllib.request.Request(self.http_url + path, method=method)
        if secret:
            req.add_header("Authorization", f"Bearer {secret}")
        if accept:
            req.add_header("Accept", accept)
        try:
            return urllib.request.urlopen(req, timeout=600)
        except urllib.error.HTTPError as e:
            body = e.read()
            try:
                p = json.loads(body)
                raise GeogsError(e.code, p.get("detail", ""), p.get("title", "")) from None
            except (ValueError, AttributeError):
                raise GeogsError(e.code, body.decode("utf-8", "replace")) from None


class Session:
    """One session: stream frames into it, then fetch what it made."""

    def __init__(self, client: Client, session_id: str, token: str):
        self.client = client
        self.id = session_id
        self.token = token

    def __repr__(self) -> str:  # never the token
        return f"Session({self.id})"

    def stream(self, frames: Iterable[Frame], window: int = 4, first_sequence: int = 0) -> Iterator[FrameResult]:
        """Sends `frames` and yields each one's result, in order. At most `window` frames are
        in flight: the next is sent only after a result comes back, and gRPC flow control holds
        the sender when the server's queue is full, so a slow server slows the client instead
        of losing frames. Frames are numbered from `first_sequence`: to go on after a
        reconnect, pass the number after the last one the server answered. An exception
        raised while producing a frame (a bad image, the caller's own iterator) ends the
        stream and is raised here."""
        slots = threading.Semaphore(max(1, window))
        done = threading.Event()
        failed: list = []

        def requests():
            yield pb.StreamFramesRequest(open=pb.OpenStream(session_id=self.id, session_token=self.token))
            try:
                for seq, f in enumerate(frames, start=first_sequence):
                    while not slots.acquire(timeout=0.1):
                        if done.is_set():
                            return
                    if done.is_set():
                        return
                    yield pb.StreamFramesRequest(frame=_frame(f, seq))
            except Exception as e:  # grpcio would swallow it as "Exception iterating requests!"
                failed.append(e)
                call.cancel()

        call = self.client._stub.StreamFrames(requests(), metadata=[("x-session-id", self.id)])
        try:
            for m in call:
                if m.HasField("result"):
                    slots.release()
                    yield _result(m.result)
                elif m.HasField("gap"):
                    # This reader fell more than 64 answers behind: the server left those out
                    # of the stream and keeps them; fetch them over REST, in order.
                    g = m.gap
                    for _ in range(g.count):
                        slots.release()
                    yield from self.frames(g.from_sequence, g.to_sequence)
        except grpc.RpcError as e:
            if failed:
                raise failed[0] from None
            raise _rpc_error(e) from None
        finally:
            done.set()
            call.cancel()
        if failed:
            raise failed[0]

    def frames(self, first: int = 0, last: Optional[int] = None) -> list:
        """The results of frames `first` to `last` (sequence numbers, inclusive; `None`: to the
        newest) as the stream sent them, from the results the server keeps (REST
        ``…/frames``; the newest 20 000). Refused frames have none."""
        out: list = []
        start = first
        while start is not None:
            page = json.loads(self._get("frames", **{"from": start}).read())
            for f in page["frames"]:
                if last is not None and f["sequence"] > last:
                    return out
                out.append(_result_json(f))
            start = page.get("next_from")
        return out

    def info(self) -> dict:
        """The session's state, counts, camera, last pose and stage timings (REST)."""
        return json.loads(self._get("").read())

    def close(self, timeout: float = 3600.0, wait: bool = True) -> dict:
        """Finishes the session (final adjustment, outputs written); returns its state.
        ``wait=False`` returns at once with state ``SESSION_STATE_CLOSING``: ``info()`` shows
        ``SESSION_STATE_CLOSED`` (REST: ``closed``) when the outputs are written.
        ``finishable`` is true when a server shutdown cut the optimisation short."""
        try:
            r = self.client._stub.CloseSession(
                pb.CloseSessionRequest(
                    session_id=self.id, session_token=self.token, return_at_once=not wait
                ),
                timeout=timeout,
                metadata=[("x-session-id", self.id)],
            )
        except grpc.RpcError as e:
            raise _rpc_error(e) from None
        return {
            "state": pb.SessionState.Name(r.state),
            "frames_processed": r.frames_processed,
            "keyframes": r.keyframes,
            "gaussians": r.gaussians,
            "loops": {
                "found": r.loops.found,
                "accepted": r.loops.accepted,
                "rejected": r.loops.rejected,
                "corrections": r.loops.corrections,
            },
            "error": r.error,
            "finishable": r.finishable,
        }

    def delete(self) -> None:
        """Closes the session and removes its data from the server."""
        self.client._http("DELETE", f"/v1/sessions/{self.id}", self.token).read()

    def trajectory(self, keyframes: bool = False) -> Trajectory:
        """Every frame's pose (or the keyframes'), camera-to-world, as optimised so far."""
        v = json.loads(self._get("trajectory", format="json", keyframes=str(keyframes).lower()).read())
        poses = v["poses"]
        return Trajectory(
            timestamps=np.array([p["timestamp"] for p in poses], dtype=np.float64),
            positions=np.array([p["position"] for p in poses], dtype=np.float64).reshape(-1, 3),
            quaternions_xyzw=np.array([p["quaternion_xyzw"] for p in poses], dtype=np.float64).reshape(-1, 4),
        )

    def trajectory_text(self, format: str = "tum", keyframes: bool = False) -> str:
        """The trajectory as a file's text: ``tum`` or ``kitti``."""
        return self._get("trajectory", format=format, keyframes=str(keyframes).lower()).read().decode()

    def render(
        self,
        pose: Optional[Union[Sequence[float], np.ndarray]] = None,
        keyframe: Optional[int] = None,
        intrinsics: Optional[Intrinsics] = None,
        width: Optional[int] = None,
        height: Optional[int] = None,
        output: str = "color",
    ) -> np.ndarray:
        """The map rendered from `pose` (tx, ty, tz, qx, qy, qz, qw or a 4×4 camera-to-world
        matrix) or from keyframe N: colour as an (H, W, 3) uint8 array, or ``output="depth"``
        as (H, W) float32 metres (0: no surface)."""
        img = self.render_image(pose, keyframe, intrinsics, width, height, output)
        if output == "depth":
            return np.asarray(img, dtype=np.float32) / 1000.0
        return np.asarray(img.convert("RGB"))

    def render_image(self, pose=None, keyframe=None, intrinsics=None, width=None, height=None, output="color", jpeg=False) -> Image.Image:
        """As `render`, as a PIL image (depth: 16-bit millimetres); `jpeg` asks for JPEG."""
        q = {"output": output}
        if (pose is None) == (keyframe is None):
            raise ValueError("give exactly one of pose and keyframe")
        if pose is not None:
            q["pose"] = ",".join(repr(float(x)) for x in _pose7(pose))
        else:
            q["keyframe"] = str(int(keyframe))
        if intrinsics is not None:
            q["intrinsics"] = ",".join(repr(float(x)) for x in intrinsics)
        if (width is None) != (height is None):
            raise ValueError("give both width and height, or neither")
        if width is not None:
            q["width"], q["height"] = str(int(width)), str(int(height))
        accept = "image/jpeg" if jpeg else "image/png"
        r = self.client._http("GET", f"/v1/sessions/{self.id}/render?" + urllib.parse.urlencode(q), self.token, accept)
        return Image.open(io.BytesIO(r.read()))

    def latest_frame(self) -> Image.Image:
        """The newest frame the session took up, reduced to at most 160 pixels wide (JPEG, as
        the viewer shows it); a 409 `GeogsError` before the first frame."""
        r = self.client._http("GET", f"/v1/sessions/{self.id}/frames/latest.jpg", self.token, "image/jpeg")
        return Image.open(io.BytesIO(r.read())).convert("RGB")

    def map_ply(self, path: Union[str, Path]) -> Path:
        """Saves the map as a 3DGS PLY (streamed to the file)."""
        return self._download("map.ply", path)

    def far_field(self, path: Union[str, Path]) -> Path:
        """Saves the far field behind the map (sky, views through windows: what has no depth)
        as its equirectangular PNG; `map_ply` does not hold it. Monocular sessions have none."""
        return self._download("far_field.png", path)

    def log(self, path: Union[str, Path]) -> Path:
        """Saves the session's MCAP log (Foxglove schemas)."""
        return self._download("log.mcap", path)

    def _get(self, route: str, **query):
        path = f"/v1/sessions/{self.id}" + (f"/{route}" if route else "")
        if query:
            path += "?" + urllib.parse.urlencode(query)
        return self.client._http("GET", path, self.token)

    def _download(self, route: str, path: Union[str, Path]) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".part")
        with self._get(route) as r, open(tmp, "wb") as f:
            shutil.copyfileobj(r, f, 1 << 20)
        os.replace(tmp, path)
        return path


def _intrinsics(k: Intrinsics, size) -> pb.Intrinsics:
    fx, fy, cx, cy = (float(x) for x in k)
    return pb.Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(size[0]), height=int(size[1]))


def _image_size(img: ImageLike) -> tuple:
    if isinstance(img, np.ndarray):
        return img.shape[1], img.shape[0]
    if isinstance(img, Image.Image):
        return img.size
    return Image.open(io.BytesIO(img)).size


def _frame(f: Frame, seq: int) -> pb.Frame:
    out = pb.Frame(sequence=seq, timestamp=float(f.timestamp))
    img = f.image
    if isinstance(img, bytes):
        out.image.encoded = img
    else:
        a = np.asarray(img.convert("RGB") if isinstance(img, Image.Image) else img)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"images are (H, W, 3) uint8, got {a.dtype} {a.shape}")
        out.image.raw_rgb8.width, out.image.raw_rgb8.height = a.shape[1], a.shape[0]
        out.image.raw_rgb8.data = np.ascontiguousarray(a).tobytes()
    if f.depth is not None:
        if isinstance(f.depth, tuple):
            png, scale = f.depth
            out.depth.png16.png, out.depth.png16.scale = png, float(scale)
        else:
            d = np.asarray(f.depth, dtype="<f4")
            out.depth.raw_f32.width, out.depth.raw_f32.height = d.shape[1], d.shape[0]
            out.depth.raw_f32.data = np.ascontiguousarray(d).tobytes()
    if f.intrinsics is not None:
        out.intrinsics.CopyFrom(_intrinsics(f.intrinsics, _image_size(img)))
    return out


def _result(r) -> FrameResult:
    p = r.pose
    return FrameResult(
        sequence=r.sequence,
        timestamp=r.timestamp,
        index=r.index,
        pose=(p.tx, p.ty, p.tz, p.qx, p.qy, p.qz, p.qw),
        keyframe=r.keyframe,
        tracking=r.tracking,
        gaussians=r.gaussians,
        queue_depth=r.queue_depth,
        dropped=r.dropped,
        processing_ms=r.processing_ms,
        map_full=r.map_full,
        loops=LoopClosure(
            found=r.loops.found,
            accepted=r.loops.accepted,
            rejected=r.loops.rejected,
            corrections=r.loops.corrections,
            max_correction_ms=r.loops.max_correction_ms,
        ),
        loop_closed=r.loop_closed,
        loop_correction_ms=r.loop_correction_ms,
        keyframes_updated={
            k.index: (k.pose.tx, k.pose.ty, k.pose.tz, k.pose.qx, k.pose.qy, k.pose.qz, k.pose.qw)
            for k in r.keyframes_updated.keyframes
        },
        anchor_index=r.anchor_index,
        mapping_lag=r.mapping_lag,
        keyframes_skipped=r.keyframes_skipped,
        keyframes_held=r.keyframes_held,
        keyframes_from_held=list(r.keyframes_from_held),
    )


def _result_json(f: dict) -> FrameResult:
    """A result as REST ``…/frames`` serves it (pose camera-to-world); loop counts are not
    kept per frame there."""
    return FrameResult(
        sequence=f["sequence"],
        timestamp=f["timestamp"],
        index=f["index"],
        pose=tuple(f["position"]) + tuple(f["quaternion_xyzw"]),
        keyframe=f["keyframe"],
        tracking=f["tracking"],
        gaussians=f["gaussians"],
        queue_depth=f["queue_depth"],
        dropped=f["dropped"],
        processing_ms=f["processing_ms"],
        map_full=f["map_full"],
        loops=LoopClosure(),
        loop_closed=f["loop_closed"],
        loop_correction_ms=f["loop_correction_ms"],
        keyframes_updated={
            k["index"]: tuple(k["position"]) + tuple(k["quaternion_xyzw"])
            for k in (f.get("keyframes_updated") or {}).get("keyframes", [])
        },
        anchor_index=f.get("anchor_index", 0),
        mapping_lag=f.get("mapping_lag", 0),
        keyframes_skipped=f.get("keyframes_skipped", 0),
        keyframes_held=f.get("keyframes_held", 0),
        keyframes_from_held=list(f.get("keyframes_from_held", [])),
    )


def _pose7(pose) -> tuple:
    a = np.asarray(pose, dtype=np.float64)
    if a.shape == (7,):
        return tuple(a)
    if a.shape == (4, 4):
        return tuple(a[:3, 3]) + _quat_xyzw(a[:3, :3])
    raise ValueError(f"a pose is 7 numbers (tx, ty, tz, qx, qy, qz, qw) or a 4x4 matrix, got shape {a.shape}")


def _quat_xyzw(r: np.ndarray) -> tuple:
    """Unit quaternion of a rotation matrix (Shepperd's method: the largest diagonal term first)."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = (v[0], v[1], v[2], (r[k, j] - r[j, k]) / s)
    q = np.asarray(q)
    return tuple(q / np.linalg.norm(q))
