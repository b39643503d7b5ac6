"""Landmark files (DESIGN.md "Landmarks"): parse, validate, save.

The 14 named points of Figure 5-1 on one frame, in pixels (OpenCV's convention: (0, 0) is the centre
of the top-left pixel).  Every problem is reported as one line naming the offending point or field.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from .actuators import LANDMARK_NAMES
from .cache import atomic_open


class LandmarkError(ValueError):
    """The landmarks are malformed or do not fit the video; one line for the user."""


class LandmarkFileError(LandmarkError):
    """The landmark file itself is missing or unreadable (an input error, not a content error)."""


@dataclass(frozen=True)
class LandmarkSet:
    frame: int
    image_size: tuple[int, int]  # (width, height)
    points: dict[str, tuple[float, float]] = field(default_factory=dict)

    def array(self) -> np.ndarray:
        """(14, 2) float64 in LANDMARK_NAMES order."""
        return np.array([self.points[n] for n in LANDMARK_NAMES], dtype=np.float64)

    def as_dict(self) -> dict:
        return {"frame": self.frame, "image_size": list(self.image_size),
                "points": {n: [float(x), float(y)] for n, (x, y) in self.points.items()}}


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise LandmarkError(f"{what} is not a number: {value!r}")
    if not math.isfinite(value):
        raise LandmarkError(f"{what} is not finite: {value!r}")
    return float(value)


def parse_landmarks(data, image_size: tuple[int, int] | None = None,
                    source: str = "landmarks") -> LandmarkSet:
    """Validate a landmark mapping; ``image_size`` (the video's (width, height)) must match."""
    if not isinstance(data, dict):
        raise LandmarkError(f"{source}: expected a JSON object with frame, image_size and points")
    frame = data.get("frame", 0)
    if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
        raise LandmarkError(f"{source}: 'frame' must be a non-negative integer, got {frame!r}")
    size = data.get("image_size")
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
        raise LandmarkError(f"{source}: 'image_size' must be [width, height] in pixels, got {size!r}")
    width, height = int(size[0]), int(size[1])
    if image_size is not None and (width, height) != tuple(int(s) for s in image_size):
        raise LandmarkError(f"{source}: image_size {width}x{height} does not match the video's "
                            f"{image_size[0]}x{image_size[1]}")
    points = data.get("points")
    if not isinstance(points, dict):
        raise LandmarkError(f"{source}: 'points' must be an object of name: [x, y]")
    missing = [n for n in LANDMARK_NAMES if n not in points]
    if missing:
        raise LandmarkError(f"{source}: missing landmark {missing[0]}"
                            + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    parsed: dict[str, tuple[float, float]] = {}
    for name, xy in points.items():
        if not isinstance(xy, (list, tuple)) or len(xy) != 2:
            raise LandmarkError(f"{source}: landmark {name} must be [x, y], got {xy!r}")
        x = _number(xy[0], f"{source}: landmark {name} x")
        y = _number(xy[1], f"{source}: landmark {name} y")
        if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
            raise LandmarkError(f"{source}: landmark {name} ({x:g}, {y:g}) is outside the "
                                f"{width}x{height} image")
        parsed[name] = (x, y)
    return LandmarkSet(frame=frame, image_size=(width, height), points=parsed)


def load_landmarks(path: str | os.PathLike, image_size: tuple[int, int] | None = None) -> LandmarkSet:
    """Read and validate a landmark JSON file."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise LandmarkFileError(f"no such landmarks file: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LandmarkFileError(f"cannot read landmarks file {path}: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LandmarkError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    return parse_landmarks(data, image_size, source=os.path.basename(path))


def save_landmarks(path: str | os.PathLike, landmarks: LandmarkSet) -> None:
    """Write ``landmarks`` as JSON atomically (temporary name, then rename)."""
    with atomic_open(os.path.abspath(path), "w", encoding="utf-8") as f:
        json.dump(landmarks.as_dict(), f, indent=1)
        f.write("\n")
