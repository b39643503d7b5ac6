"""On-disk cache for expensive precomputations (FEM matrices, modal bases, Riccati solutions).

DESIGN.md: ``$FACSPLUS_CACHE_DIR``, else the extension's user folder inside Blender (the Blender
layer calls :func:`set_default_cache_dir` with ``bpy.utils.extension_path_user``), else
``~/.cache/facsplus``.  Entries are ``.npz`` files named by a SHA-256 of everything that determines
them (model, materials, muscle table, frame interval, code version) and are written atomically
(temporary name + ``os.replace``), so a crash or a cancel never leaves a half-written entry.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from . import MODEL_VERSION

_default_dir: Path | None = None
_log = logging.getLogger("facsplus")
_unwritable_warned: set[str] = set()

#: A temporary this old was left by a process that was killed (an atomic write takes seconds).
STALE_TEMP_S = 3600.0


def set_default_cache_dir(path: str | os.PathLike | None) -> None:
    """Set the folder used when ``$FACSPLUS_CACHE_DIR`` is not set (Blender's extension folder)."""
    global _default_dir
    _default_dir = Path(path) if path else None


def _cache_folder() -> Path:
    env = os.environ.get("FACSPLUS_CACHE_DIR")
    if env:
        return Path(env)
    if _default_dir is not None:
        return _default_dir
    return Path.home() / ".cache" / "facsplus"


def cache_dir() -> Path:
    """The cache folder (module docstring), made if it does not exist."""
    path = _cache_folder()
    path.mkdir(parents=True, exist_ok=True)
    return path


def _feed(h: "hashlib._Hash", obj) -> None:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"nd{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif isinstance(obj, (list, tuple)):
        h.update(f"seq{len(obj)}".encode())
        for item in obj:
            _feed(h, item)
    elif isinstance(obj, dict):
        h.update(f"map{len(obj)}".encode())
        for key in sorted(obj):
            h.update(str(key).encode())
            _feed(h, obj[key])
    elif isinstance(obj, float):
        h.update(repr(float(obj)).encode())
    else:
        h.update(json.dumps(obj, sort_keys=True, default=str).encode())


def content_hash(*parts) -> str:
    """Stable SHA-256 hex digest of arrays, numbers, strings and nested containers."""
    h = hashlib.sha256(f"facsplus-model-{MODEL_VERSION}".encode())
    for p in parts:
        _feed(h, p)
    return h.hexdigest()


def _umask() -> int:
    try:            # Linux: read it without changing it (os.umask would, for every thread)
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def mkstemp_default_mode(**kwargs) -> tuple[int, str]:
    """:func:`tempfile.mkstemp` for a file that is renamed onto an output: its permissions are the
    ones ``open()`` would give (0o666 less the umask) — mkstemp's private 0o600 would otherwise
    survive the rename, and a CSV or ``.npz`` written for a team would be readable by its owner
    only."""
    fd, name = tempfile.mkstemp(**kwargs)
    try:
        os.chmod(name, 0o666 & ~_umask())
    except BaseException:
        os.close(fd)
        os.unlink(name)
        raise
    return fd, name


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", **open_kwargs):
    """Open a temporary file beside ``path`` for writing: renamed onto ``path`` when the block
    ends cleanly, removed on any exception (``KeyboardInterrupt`` included), so ``path`` is never
    half-written.  Its permissions are those ``open()`` would give (:func:`mkstemp_default_mode`)."""
    path = Path(path)
    fd, tmp = mkstemp_default_mode(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_save_npz(path: str | os.PathLike, **arrays) -> None:
    """Write ``arrays`` to ``path`` under a temporary name in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as f:
        np.savez(f, **arrays)


def sweep_stale_temps(folder: str | os.PathLike, pattern: str = ".*.tmp") -> None:
    """Remove temporaries matching ``pattern`` in ``folder`` that a killed process left behind
    (older than :data:`STALE_TEMP_S`; a live writer's are younger and stay)."""
    now = time.time()
    for tmp in Path(folder).glob(pattern):
        try:
            if now - tmp.stat().st_mtime > STALE_TEMP_S:
                tmp.unlink()
        except OSError:
            pass


def cached(kind: str, key: str, build: Callable[[], dict]) -> dict:
    """Return the arrays cached as ``<kind>-<key>.npz``, building and storing them if absent.

    ``build`` returns a dict of numpy arrays (scipy sparse matrices must be split by the caller).
    A corrupt entry (a truncated copy included) is rebuilt rather than trusted.  A cache folder
    that cannot be written is worked around: the arrays are built each time, with one warning.
    """
    try:
        folder = cache_dir()
    except OSError as exc:
        folder = None
        _warn_unwritable(_cache_folder(), exc)
    path = folder / f"{kind}-{key[:32]}.npz" if folder is not None else None
    if path is not None and path.exists():
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
            pass
    arrays = build()
    if path is not None:
        try:
            sweep_stale_temps(folder)
            atomic_save_npz(path, **arrays)
        except OSError as exc:
            _warn_unwritable(folder, exc)
    return arrays


def _warn_unwritable(folder, exc: OSError) -> None:
    if str(folder) in _unwritable_warned:
        return
    _unwritable_warned.add(str(folder))
    _log.warning(f"facsplus: note: cannot write the cache folder {folder} "
                 f"({exc.strerror or exc}); working without a cache, so the FEM matrices are "
                 f"rebuilt on every run (set FACSPLUS_CACHE_DIR to a writable folder)")
