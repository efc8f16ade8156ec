"""Python client of the GeoGS reconstruction service.

>>> from geogs_client import Client, read_folder
>>> client = Client("http://127.0.0.1:50051", http_url="http://127.0.0.1:8080")
>>> kind, frames = read_folder("tests/fixtures/icl_livingroom1_60")
>>> session = client.create_session(name="living room")
>>> for r in session.stream(frames):
...     print(r.sequence, r.pose, r.keyframe)
>>> session.close()
>>> image = session.render(pose=session.trajectory().pose(5))
"""

from .client import (
    Client,
    Frame,
    FrameResult,
    GeogsError,
    LoopClosure,
    Session,
    Trajectory,
    follow,
)
from .datasets import read_folder

__all__ = [
    "Client",
    "Frame",
    "FrameResult",
    "GeogsError",
    "LoopClosure",
    "Session",
    "Trajectory",
    "follow",
    "read_folder",
]
__version__ = "0.1.0"
