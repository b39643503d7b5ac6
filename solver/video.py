"""Video input: a strict readability probe and a frame reader with the frames' own timestamps.

DESIGN.md: a video counts as readable only if the file exists, it is not an image, its fps and
frame count are positive and at least two frames decode (Blender itself loads garbage as a 0-frame
clip without complaint, so every entry point probes first).  Frame numbers are 0-based indices in
decoding order; ``timestamp`` is the decoded frame's own time (``CAP_PROP_POS_MSEC``), which differs
from ``i / fps`` in variable-frame-rate footage.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterator

import numpy as np

# FFmpeg's own log lines ("moov atom not found", ...) would break the one-line-error promise; the
# probe reports the problem itself.  Read by OpenCV when videoio first opens a file.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
import cv2  # noqa: E402

#: File signatures of still-image formats (OpenCV's FFmpeg backend "opens" images as 1-frame videos).
_IMAGE_MAGIC = (
    b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"GIF87a", b"GIF89a", b"BM", b"II*\x00", b"MM\x00*",
    b"RIFF",  # WebP is RIFF....WEBP; AVI is RIFF....AVI  (told apart below)
)
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".gif", ".tif", ".tiff", ".webp", ".exr",
                   ".hdr", ".tga", ".ppm", ".pgm", ".pbm", ".jp2", ".dpx", ".psd"}


class VideoError(Exception):
    """The input is not a readable video; the message is one line for the user."""


@dataclass(frozen=True)
class VideoInfo:
    path: str
    width: int
    height: int
    fps: float
    frames: int  # decodable frame count as the container reports it (checked >= 2 decode)

    @property
    def image_size(self) -> tuple[int, int]:
        return (self.width, self.height)

    def as_dict(self) -> dict:
        return {"path": self.path, "width": self.width, "height": self.height,
                "fps": self.fps, "frames": self.frames}


def _looks_like_image(path: str) -> bool:
    if os.path.splitext(path)[1].lower() in _IMAGE_SUFFIXES:
        return True
    with open(path, "rb") as f:
        head = f.read(16)
    for magic in _IMAGE_MAGIC:
        if head.startswith(magic):
            return magic != b"RIFF" or head[8:12] == b"WEBP"
    return False


def _open(path: str) -> cv2.VideoCapture:
    previous = cv2.setLogLevel(2)  # errors only: the "can't capture by name" warning is ours to word
    try:
        cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    finally:
        cv2.setLogLevel(previous)
    if not cap.isOpened():
        cap.release()
        # (a file that went away after the probe is named as the probe names it)
        raise VideoError(f"{'not a readable video' if os.path.exists(path) else 'no such file'}: "
                         f"{path}")
    # A phone's portrait take is stored landscape with a rotation in its metadata.  Blender shows
    # it rotated, so the frames (and the size the probe reports) must be too, or landmarks placed
    # on the clip in Blender would not match the frames analysed.
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return cap


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Check that ``path`` is a readable video and return its size, rate and frame count.

    Raises :class:`VideoError` with a one-line message for a missing file, a folder, an empty or
    truncated file, a text file, a still image, or a stream with fewer than two decodable frames.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise VideoError(f"no such file: {path}")
    if os.path.isdir(path):
        raise VideoError(f"is a folder, not a video: {path}")
    if os.path.getsize(path) == 0:
        raise VideoError(f"empty file, not a video: {path}")
    if not os.access(path, os.R_OK):
        raise VideoError(f"cannot read: {path}")
    if _looks_like_image(path):
        raise VideoError(f"is a still image, not a video: {path}")
    cap = _open(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        frames = int(count) if np.isfinite(count) and count > 0 else 0
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if not np.isfinite(fps) or fps <= 0 or frames <= 0 or width <= 0 or height <= 0:
            raise VideoError(f"not a readable video (no frame rate or frame count): {path}")
        decoded = sum(1 for _ in range(2) if cap.read()[0])
        if decoded < 2:
            raise VideoError(f"fewer than two decodable frames: {path}")
    finally:
        cap.release()
    return VideoInfo(path=os.path.abspath(path), width=width, height=height, fps=fps, frames=frames)


def read_frames(path: str | os.PathLike, start: int = 0, end: int | None = None
                ) -> Iterator[tuple[int, float, np.ndarray]]:
    """Yield ``(index, timestamp_s, bgr)`` for video frames ``start..end`` (inclusive).

    Frames before ``start`` are decoded and dropped rather than seeked past: seeking in
    long-GOP streams lands on key frames, and the contract numbers frames in decoding order.
    Stops quietly at the last decodable frame of a stream that ends early.
    """
    cap = _open(os.fspath(path))
    try:
        index = 0
        while end is None or index <= end:
            if index < start:
                if not cap.grab():
                    return
                index += 1
                continue
            ok, frame = cap.read()
            if not ok:
                return
            yield index, cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, frame
            index += 1
    finally:
        cap.release()


def to_gray(bgr: np.ndarray) -> np.ndarray:
    """Luma (uint8) of a decoded frame; grey frames pass through."""
    if bgr.ndim == 2:
        return bgr
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
