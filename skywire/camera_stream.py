"""The camera stream's wire format: a fixed 32-byte header, then the image bytes.

The bridge sends one frame per control tick on its own loopback TCP channel (default port 5600),
stamped in simulation time; in lockstep a tick's frame is written before that tick's HIL_SENSOR.

Byte format (little-endian, no padding; ``struct`` format :data:`HEADER_FORMAT`)::

    offset  size  field        meaning
    0       4     magic        b"SDCF" (skydodge camera frame)
    4       2     version      1
    6       2     header_len   32 (bytes of this header; a reader skips any extra)
    8       8     time_usec    simulation time of the frame, µs (the tick's HIL_SENSOR.time_usec)
    16      4     frame_id     0, 1, 2 ... per stream
    20      2     width        pixels
    22      2     height       pixels
    24      1     encoding     0 = RGB8 (rows top to bottom, H x W x 3 bytes), 1 = JPEG
    25      1     reserved     0
    26      2     reserved     0
    28      4     payload_len  bytes of image data that follow

A reader that meets a bad magic or version drops the connection (the stream cannot resync).
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"SDCF"
VERSION = 1
HEADER_FORMAT = "<4sHHQIHHBBHI"
HEADER = struct.Struct(HEADER_FORMAT)
HEADER_LEN = HEADER.size  # 32
ENCODING_RGB8 = 0
ENCODING_JPEG = 1
ENCODINGS = {ENCODING_RGB8: "rgb8", ENCODING_JPEG: "jpeg"}
MAX_PAYLOAD = 64 * 1024 * 1024


class CameraStreamError(ValueError):
    """A frame header that does not parse (bad magic, version or sizes)."""


@dataclass(frozen=True)
class FrameHeader:
    time_usec: int
    frame_id: int
    width: int
    height: int
    encoding: int
    payload_len: int

    def pack(self) -> bytes:
        return HEADER.pack(MAGIC, VERSION, HEADER_LEN, self.time_usec, self.frame_id, self.width, self.height,
                           self.encoding, 0, 0, self.payload_len)

    @classmethod
    def unpack(cls, data: bytes) -> tuple[FrameHeader, int]:
        """Parse a header; returns it and the header length to skip."""
        if len(data) < HEADER_LEN:
            raise CameraStreamError(f"camera header needs {HEADER_LEN} bytes, got {len(data)}")
        magic, version, hlen, t, fid, w, h, enc, _, _, plen = HEADER.unpack_from(data)
        if magic != MAGIC:
            raise CameraStreamError(f"bad camera frame magic {magic!r}")
        if version != VERSION:
            raise CameraStreamError(f"unsupported camera stream version {version}")
        if hlen < HEADER_LEN or enc not in ENCODINGS or plen > MAX_PAYLOAD:
            raise CameraStreamError(f"bad camera header (header_len {hlen}, encoding {enc}, payload {plen})")
        if enc == ENCODING_RGB8 and plen != w * h * 3:
            raise CameraStreamError(f"RGB8 payload of {plen} bytes does not match {w}x{h}")
        return cls(t, fid, w, h, enc, plen), hlen


def encode_frame(rgb: np.ndarray, time_usec: int, frame_id: int, jpeg_quality: int | None = None) -> bytes:
    """Header + payload of an (H, W, 3) uint8 RGB image (RGB8, or JPEG when a quality is given)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got {rgb.shape}")
    h, w = rgb.shape[:2]
    if jpeg_quality is None:
        payload, enc = rgb.tobytes(), ENCODING_RGB8
    else:
        import cv2

        ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError("JPEG encoding failed")
        payload, enc = buf.tobytes(), ENCODING_JPEG
    return FrameHeader(time_usec, frame_id, w, h, enc, len(payload)).pack() + payload


def decode_payload(header: FrameHeader, payload: bytes) -> np.ndarray:
    """The (H, W, 3) uint8 RGB image of a frame."""
    if header.encoding == ENCODING_RGB8:
        return np.frombuffer(payload, np.uint8).reshape(header.height, header.width, 3)
    import cv2

    bgr = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CameraStreamError("JPEG payload does not decode")
    return np.ascontiguousarray(bgr[:, :, ::-1])


class FrameReader:
    """Incremental reader of a camera stream on a socket (non-blocking use: :meth:`poll`)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._buf = bytearray()
        self.frames = 0
        self.bytes_in = 0

    def poll(self) -> list[tuple[FrameHeader, np.ndarray]]:
        """Read what is available without blocking; return the complete frames. Raises on EOF."""
        while True:
            try:
                chunk = self.sock.recv(1 << 20)
            except (BlockingIOError, InterruptedError):
                break
            if not chunk:
                raise ConnectionError("camera stream closed by the sender")
            self._buf += chunk
            self.bytes_in += len(chunk)
        return self._split()

    def _split(self) -> list[tuple[FrameHeader, np.ndarray]]:
        out = []
        buf = self._buf
        while len(buf) >= HEADER_LEN:
            hdr, hlen = FrameHeader.unpack(bytes(buf[:HEADER_LEN]))
            if len(buf) < hlen + hdr.payload_len:
                break
            payload = bytes(buf[hlen:hlen + hdr.payload_len])
            del buf[:hlen + hdr.payload_len]
            out.append((hdr, decode_payload(hdr, payload)))
            self.frames += 1
        return out
