"""Test media made on the spot: short clips, images, broken files (never from ../shared)."""
from __future__ import annotations

import os
from pathlib import Path

# As in solver.video: FFmpeg's own log lines must not reach stderr (read once, at first video use).
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
import cv2  # noqa: E402
import numpy as np


def textured_frames(n: int = 12, size: tuple[int, int] = (160, 120), shift: float = 0.5) -> list[np.ndarray]:
    """``n`` BGR frames of the astronaut photo drifting right by ``shift`` px per frame."""
    from skimage import data

    width, height = size
    img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    img = cv2.resize(img[20:260, 120:440], (width + 40, height + 40), interpolation=cv2.INTER_AREA)
    frames = []
    for i in range(n):
        M = np.float32([[1, 0, -20 + i * shift], [0, 1, -20]])
        frames.append(cv2.warpAffine(img, M, (width, height), flags=cv2.INTER_CUBIC))
    return frames


def write_clip(path: Path, frames: list[np.ndarray], fps: float = 25.0, fourcc: str = "mp4v") -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def truncated_copy(src: Path, dst: Path, fraction: float = 0.5) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def rotated_copy(src: Path, dst: Path) -> Path:
    """``src`` (an mp4 with one track, as ``write_clip`` makes) with a 90° display rotation in its
    track header, as a phone records a portrait take: the stored frames stay landscape."""
    import struct

    data = bytearray(src.read_bytes())
    i = data.find(b"tkhd")
    assert i > 0 and data[i + 4] == 0, "expects a version-0 track header"
    m = i + 4 + 40          # version/flags, times, track id, duration, layer, group, volume
    data[m:m + 36] = struct.pack(">9i", 0, 0x00010000, 0, -0x00010000, 0, 0, 0, 0, 0x40000000)
    dst.write_bytes(bytes(data))
    return dst
