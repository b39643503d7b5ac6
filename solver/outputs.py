"""Output files of a conversion (DESIGN.md "Output files"): CSV, JSON and the result ``.npz``.

Writers take plain arrays (no bpy) and never leave a partial file: each writes to a temporary name
beside its target; :class:`OutputSet` renames all of them only when every one has succeeded.
"""
from __future__ import annotations

import errno
import glob
import io
import json
import os
from pathlib import Path

import numpy as np

from .actuators import ACTUATOR_IDS, ACTUATION_RANGE, AU_NAMES, LANDMARK_NAMES, au_intensities
from .cache import mkstemp_default_mode, sweep_stale_temps

POSE_COLUMNS = ("pose_tx", "pose_ty", "pose_scale", "pose_roll")


def csv_header() -> list[str]:
    cols = ["frame", "timestamp", "success", "confidence", *POSE_COLUMNS]
    for name in LANDMARK_NAMES:
        cols += [f"lm_{name}_x", f"lm_{name}_y"]
    cols += [f"act_{a}" for a in ACTUATOR_IDS]
    cols += [f"au_{au}" for au in AU_NAMES]
    return cols


def csv_table(result) -> np.ndarray:
    """(T, n_columns) float64 matrix of the CSV's rows (column order of :func:`csv_header`)."""
    T = len(result.frames)
    acts = np.asarray(result.actuations, dtype=np.float64)
    return np.column_stack([
        np.asarray(result.frames, dtype=np.float64),
        np.asarray(result.timestamps, dtype=np.float64),
        np.asarray(result.success, dtype=np.float64),
        np.asarray(result.confidence, dtype=np.float64),
        np.asarray(result.pose, dtype=np.float64).reshape(T, 4),
        np.asarray(result.landmarks_px, dtype=np.float64).reshape(T, 2 * len(LANDMARK_NAMES)),
        acts,
        au_intensities(acts),
    ])


def write_csv(path: str | os.PathLike, result) -> None:
    """One row per analysed frame; plain commas, header row, '.' decimals, LF line ends."""
    table = csv_table(result)
    formats = ["%d", "%.6f", "%d", "%.4f", "%.4f", "%.4f", "%.6f", "%.4f"]
    formats += ["%.3f"] * (2 * len(LANDMARK_NAMES))
    formats += ["%.5f"] * len(ACTUATOR_IDS) + ["%.3f"] * len(AU_NAMES)
    buf = io.StringIO()
    buf.write(",".join(csv_header()) + "\n")
    np.savetxt(buf, table, fmt=formats, delimiter=",", newline="\n")
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(buf.getvalue())


def read_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Columns of a FACS+ CSV by name (for *Load FACS+ result* and analysis)."""
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    missing = [c for c in csv_header() if c not in header]
    if missing:
        raise ValueError(f"{os.path.basename(path)}: not a FACS+ CSV (no column {missing[0]})")
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: table[:, i] for i, name in enumerate(header)}


def count_clipped(actuations: np.ndarray) -> int:
    lo, hi = ACTUATION_RANGE
    a = np.asarray(actuations)
    return int(np.count_nonzero((a <= lo) | (a >= hi)))


def write_json(path: str | os.PathLike, metadata: dict) -> None:
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        json.dump(metadata, f, indent=1, sort_keys=False)
        f.write("\n")


RESULT_ARRAYS = ("frames", "timestamps", "actuations", "modal", "displacements", "landmarks_px",
                 "pose", "innovation", "confidence", "success")


def write_result(path: str | os.PathLike, result, metadata: dict) -> None:
    """The ``--result`` archive: every per-frame estimator output plus the JSON metadata.

    Extra arrays for re-applying the result to a scene: the placement's fitted vertices and
    similarity, the model hash and, when the insertions were calibrated, their shifts (36, 2).
    """
    arrays = {k: np.asarray(getattr(result, k)) for k in RESULT_ARRAYS}
    p = result.placement
    if p is not None:
        arrays["placement_vertices"] = np.asarray(p.vertices, dtype=np.float64)
        arrays["placement_similarity"] = np.array([p.scale, p.roll_deg, *p.translation], dtype=np.float64)
        arrays["placement_frame"] = np.array(p.frame)
        arrays["placement_image_size"] = np.array(p.image_size)
    shift = getattr(result, "insertion_shift", None)
    if shift is not None:
        arrays["insertion_shift"] = np.asarray(shift, dtype=np.float64)
    arrays["metadata_json"] = np.array(json.dumps(metadata))
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


class OutputSet:
    """Temporary files for several outputs that appear together or not at all.

    ``with OutputSet({"csv": "a.csv", ...}) as out: write_csv(out.temp("csv"), r)`` — on success
    every temporary is renamed onto its target; on any exception (``KeyboardInterrupt`` included)
    all temporaries are removed and no target is touched.  Renames are one after another, so a
    process killed between them (SIGKILL: no exception) can leave some targets renamed: the JSON
    is renamed last, so where it is, the set is complete.  Temporaries such a kill left beside
    a target are removed by a later run once they are stale (``cache.STALE_TEMP_S``).
    """

    def __init__(self, targets: dict[str, str | os.PathLike]):
        self.targets = {k: Path(v) for k, v in targets.items() if v}
        self._temps: dict[str, Path] = {}

    def temp(self, kind: str) -> Path:
        """The temporary beside ``kind``'s target.  An ``OSError`` names the target (the file
        the user asked for), not the hidden temporary."""
        if kind not in self._temps:
            target = self.targets[kind]
            if target.is_dir():
                raise IsADirectoryError(errno.EISDIR, "it is a folder; give a file name",
                                        str(target))
            if target.parent.is_dir():
                sweep_stale_temps(target.parent, f".{glob.escape(target.stem)}.*.tmp"
                                                 f"{glob.escape(target.suffix)}")
            try:
                fd, name = mkstemp_default_mode(prefix=f".{target.stem}.",
                                                suffix=f".tmp{target.suffix}", dir=target.parent)
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, str(target)) from None
            os.close(fd)
            self._temps[kind] = Path(name)
        return self._temps[kind]

    def check_writable(self) -> None:
        """Raise ``OSError`` now if any target's folder cannot take a file (before long work)."""
        for kind in self.targets:
            self.temp(kind)

    def __enter__(self) -> "OutputSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if isinstance(exc, OSError) and exc.filename:   # (a write failed: name the user's file)
            for kind, tmp in self._temps.items():
                if os.path.abspath(str(exc.filename)) == os.path.abspath(tmp):
                    exc.filename = str(self.targets[kind])
        if exc_type is None:
            for kind, tmp in sorted(self._temps.items(), key=lambda item: item[0] == "json"):
                os.replace(tmp, self.targets[kind])
            self._temps.clear()
        else:
            self.discard()
        return False

    def discard(self) -> None:
        for tmp in self._temps.values():
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
        self._temps.clear()
