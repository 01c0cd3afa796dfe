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
MAX_SIDE_PX = 4096  # the largest frame side a reader takes (a header claiming more is refused, not allocated)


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
        if not (0 < w <= MAX_SIDE_PX and 0 < h <= MAX_SIDE_PX):
            raise CameraStreamError(f"bad camera frame size {w}x{h} (1..{MAX_SIDE_PX} px a side)")
        if enc == ENCODING_RGB8 and plen != w * h * 3:
            raise CameraStreamError(f"RGB8 payload of {plen} bytes does not match {w}x{h}")
        if enc == ENCODING_JPEG and not 0 < plen <= w * h * 3 + 4096:  # a JPEG is never much above raw
            raise CameraStreamError(f"JPEG payload of {plen} bytes for a {w}x{h} frame")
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
    if bgr.shape[:2] != (header.height, header.width):
        raise CameraStreamError(f"JPEG of {bgr.shape[1]}x{bgr.shape[0]} in a {header.width}x{header.height} frame")
    return np.ascontiguousarray(bgr[:, :, ::-1])


class FrameReader:
    """Incremental reader of a camera stream on a socket (non-blocking use: :meth:`poll`).

    Bad input never raises out of :meth:`poll` but the sender closing the stream (ConnectionError): a
    header that does not parse is skipped up to the next ``SDCF`` magic, a payload that does not decode
    drops its frame, each counted in :attr:`errors`. At most ``keep`` decoded frames are returned per
    poll (the newest; older ones of a burst are dropped, counted), and the buffer holds at most one
    partial frame beyond the chunk being read.
    """

    def __init__(self, sock: socket.socket, keep: int = 4) -> None:
        self.sock = sock
        self.keep = keep
        self._buf = bytearray()
        self.frames = 0
        self.bytes_in = 0
        self.errors: dict[str, int] = {}
        self.closed = False  # the sender closed the stream (frames read before it are still returned)

    def _error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1

    def poll(self) -> list[tuple[FrameHeader, np.ndarray]]:
        """Read what is available without blocking; return the newest complete frames. Once the sender has
        closed the stream (:attr:`closed`, after the frames that came before it), raises ConnectionError."""
        if self.closed:
            raise ConnectionError("camera stream closed by the sender")
        out: list[tuple[FrameHeader, np.ndarray]] = []
        while True:
            try:
                chunk = self.sock.recv(1 << 20)
            except (BlockingIOError, InterruptedError):
                break
            if not chunk:
                self.closed = True
                break
            self._buf += chunk
            self.bytes_in += len(chunk)
            out.extend(self._split())
            if len(out) > self.keep:
                self.errors["dropped_frames"] = self.errors.get("dropped_frames", 0) + len(out) - self.keep
                out = out[-self.keep:]
        return out

    def feed(self, data: bytes) -> list[tuple[FrameHeader, np.ndarray]]:
        """Decode from bytes rather than the socket (tests, recorded streams)."""
        self._buf += data
        return self._split()

    def _split(self) -> list[tuple[FrameHeader, np.ndarray]]:
        out = []
        buf = self._buf
        while len(buf) >= HEADER_LEN:
            try:
                hdr, hlen = FrameHeader.unpack(bytes(buf[:HEADER_LEN]))
            except CameraStreamError:
                self._error("bad_header")
                nxt = buf.find(MAGIC, 1)  # resynchronise on the next frame's magic
                del buf[:nxt if nxt > 0 else max(1, len(buf) - len(MAGIC) + 1)]
                continue
            if len(buf) < hlen + hdr.payload_len:
                break
            payload = bytes(buf[hlen:hlen + hdr.payload_len])
            del buf[:hlen + hdr.payload_len]
            try:
                out.append((hdr, decode_payload(hdr, payload)))
            except CameraStreamError:
                self._error("bad_payload")
                continue
            self.frames += 1
        return out
