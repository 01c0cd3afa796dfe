"""Flight videos: H.264 in MP4 (what browsers and chat previews play), with a small text overlay.

Encoding uses PyAV (FFmpeg with libx264, the ``record`` extra: ``pip install 'skydodge[record]'``);
OpenCV's wheels carry no H.264 encoder. Frames are RGB uint8; odd sizes are padded to even ones,
as yuv420p needs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def overlay(rgb: np.ndarray, lines: list[str]) -> np.ndarray:
    """``rgb`` with ``lines`` written in its top-left corner (white on a dark band), a copy."""
    import cv2

    img = np.ascontiguousarray(rgb).copy()
    scale, row_px = 0.4, 13
    band_w = min(img.shape[1], 8 + max((len(t) for t in lines), default=0) * 7)
    img[: 4 + row_px * len(lines), :band_w] //= 3
    for i, text in enumerate(lines):
        cv2.putText(img, text, (4, 11 + row_px * i), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


class H264Writer:
    """Write RGB frames to an H.264 MP4 at ``fps``; open on the first frame (its size), close() to finish."""

    def __init__(self, path: str | Path, fps: int) -> None:
        import av  # noqa: F401 - fails here, at start-up, without the record extra
        self.path, self.fps = Path(path), fps
        self._container = self._stream = None
        self.frames = 0

    def write(self, rgb: np.ndarray) -> None:
        import av

        h, w = rgb.shape[:2]
        if self._container is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._container = av.open(str(self.path), "w")
            self._stream = self._container.add_stream("libx264", rate=self.fps)
            self._stream.width, self._stream.height = w + w % 2, h + h % 2
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": "23", "preset": "veryfast"}
        if w % 2 or h % 2:
            rgb = np.pad(rgb, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb, dtype=np.uint8), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            self._container = None
