"""Camera sources: the SITL stream or any OpenCV ``VideoCapture`` (device index, file, RTSP URL).

``open_camera(spec)``:

- ``sim:tcp:HOST:PORT`` — the bridge's camera stream (:mod:`skydodge.skywire.camera_stream`), frames
  stamped in simulation time;
- ``0``, ``1`` … — an OpenCV device index;
- anything else — a file or URL handed to ``cv2.VideoCapture`` (``rtsp://…``, ``video.mp4``).
  These frames carry no simulation time: they are stamped with the time of the sample they are
  read for, and a source that stops delivering is reported as missing.

Frames are :class:`CameraFrame` (``rgb`` H x W x 3 uint8, ``time_s``), the same attributes the
in-process rollout hands a vision policy.
"""

from __future__ import annotations

import logging
import select
import socket
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from skydodge.skywire.camera_stream import FrameReader

log = logging.getLogger(__name__)


@dataclass
class CameraFrame:
    rgb: np.ndarray
    time_usec: int
    frame_id: int

    @property
    def time_s(self) -> float:
        return self.time_usec * 1e-6


class SimStreamCamera:
    """Client of the bridge's camera stream."""

    def __init__(self, host: str, port: int, connect_timeout_s: float = 30.0) -> None:
        self.host, self.port = host, port
        self.connect_timeout_s = connect_timeout_s
        self.sock: socket.socket | None = None
        self.reader: FrameReader | None = None
        self.latest: CameraFrame | None = None
        self.recent: deque[CameraFrame] = deque(maxlen=8)
        self.frames = 0
        self.closed = False

    def open(self) -> SimStreamCamera:
        deadline = time.monotonic() + self.connect_timeout_s
        while True:
            try:
                self.sock = socket.create_connection((self.host, self.port), timeout=2.0)
                break
            except OSError as exc:
                if time.monotonic() >= deadline:
                    raise ConnectionError(f"cannot connect to the camera stream {self.host}:{self.port}: "
                                          f"{exc}") from None
                time.sleep(0.1)
        self.sock.setblocking(False)
        self.reader = FrameReader(self.sock)
        return self

    @property
    def errors(self) -> dict[str, int]:
        """Stream errors by kind (bad headers skipped, payloads that did not decode, dropped frames, closed)."""
        out = dict(self.reader.errors) if self.reader is not None else {}
        if self.closed:
            out["closed"] = 1
        return out

    def poll(self) -> None:
        """Take in whatever frames have arrived (keeps the sender's socket drained). Never raises: a closed
        stream is logged once and delivers no more frames (a vision policy then gets the failsafe)."""
        if self.closed or self.reader is None:
            return
        try:
            frames = self.reader.poll()
        except OSError as exc:  # ConnectionError and friends: the sender is gone
            self.closed = True
            log.error("camera stream %s:%d lost: %s", self.host, self.port, exc)
            return
        for hdr, rgb in frames:
            self.latest = CameraFrame(rgb, hdr.time_usec, hdr.frame_id)
            self.recent.append(self.latest)
            self.frames += 1
        if self.reader.closed:
            self.closed = True
            log.error("camera stream %s:%d closed by the sender", self.host, self.port)

    def frame_for(self, time_usec: int, timeout_s: float, max_age_usec: int) -> CameraFrame | None:
        """The frame of sample ``time_usec``: wait up to ``timeout_s`` for it, else the newest one not
        after it and no older than ``max_age_usec``, else None."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            if self.latest is not None and self.latest.time_usec >= time_usec:
                break
            left = deadline - time.monotonic()
            if left <= 0 or self.closed:
                break
            select.select([self.sock], [], [], left)
        for f in reversed(self.recent):
            if f.time_usec <= time_usec:
                return f if time_usec - f.time_usec <= max_age_usec else None
        return None

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class OpenCVCamera:
    """A ``cv2.VideoCapture`` source (device index, file or URL)."""

    def __init__(self, source: int | str) -> None:
        self.source = source
        self.cap = None
        self.frames = 0
        self.latest: CameraFrame | None = None

    def open(self) -> OpenCVCamera:
        import cv2

        self.cap = cv2.VideoCapture(self.source)
        if not self.cap.isOpened():
            raise ConnectionError(f"OpenCV cannot open camera source {self.source!r}")
        return self

    def poll(self) -> None:
        pass

    def frame_for(self, time_usec: int, timeout_s: float, max_age_usec: int) -> CameraFrame | None:
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            return None
        self.latest = CameraFrame(np.ascontiguousarray(bgr[:, :, ::-1]), time_usec, self.frames)
        self.frames += 1
        return self.latest

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


def open_camera(spec: str, connect_timeout_s: float = 30.0) -> SimStreamCamera | OpenCVCamera:
    """A camera source from its spec (see the module docstring); opened."""
    if spec.startswith("sim:"):
        rest = spec[4:]
        if rest.startswith("tcp:"):
            rest = rest[4:]
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"camera spec {spec!r}: expected sim:tcp:HOST:PORT")
        return SimStreamCamera(host, int(port), connect_timeout_s).open()
    return OpenCVCamera(int(spec) if spec.isdigit() else spec).open()
