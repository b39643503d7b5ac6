"""Expression recognition by peak-actuation feature vectors and dot products (§6.2, §7.2).

Training turns each labelled clip's dominant expression event into a feature vector
(:func:`solver.analysis.event_feature`); a class is represented by the normalised mean of its
features; recognition scores every event of a clip against every class by the dot product and ranks
the classes (Tables 7.1, 7.2).

The database is a JSON file::

    {"format": "facsplus-expression-db", "format_version": 1,
     "model_version": "1", "model_hash": "…" | null, "feature": {"temporal": false, …},
     "classes": ["smile", …], "means": {"smile": [36 floats], …}, "counts": {"smile": 8, …},
     "subjects": ["synth01", …], "source": "what it was built from",
     "quality": "accurate" | null}     # the analysis preset of its conversions

It is only valid for the solver model version it was trained with (actuations of another model
version mean something else), so loading one from another version raises :class:`DatabaseError`.

The ``*_command`` functions are the bodies of ``facsplus train`` and ``facsplus recognize``: they
print, return an exit code (DESIGN.md: 0 ok, 1 processing error, 2 bad usage or a bad training list,
3 unreadable input, 4 no face) and never raise for bad input.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
import json
import math
import os
from pathlib import Path
import sys
from typing import Callable, Iterable

import numpy as np

from . import MODEL_VERSION
from .actuators import EXPRESSION_NAMES, N_ACTUATORS
from .cache import atomic_open
from .analysis import (AnalysisError, Event, FeatureOptions, class_mean, detect_events,
                       dominant_event, event_feature)

DB_FORMAT = "facsplus-expression-db"
DB_FORMAT_VERSION = 1
#: The database shipped with the extension (rebuilt by ``scripts/build_default_db.py``).
DEFAULT_DB = Path(__file__).resolve().parent.parent / "data" / "default_db.json"
NO_EVENT_MESSAGE = "no expression event found"


class DatabaseError(ValueError):
    """An expression database that is missing, malformed or from another model version."""

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(message)
        self.exit_code = exit_code


class TrainingError(ValueError):
    """Training data that cannot be used (empty, unlabelled, no expression in a clip)."""

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(message)
        self.exit_code = exit_code


class ResultError(ValueError):
    """A result ``.npz`` that is missing, unreadable or lacks the keys the analysis needs."""


# --- results -----------------------------------------------------------------------------------
@dataclass
class ResultSeries:
    """What the analysis needs from a conversion result (DESIGN.md "Result")."""

    actuations: np.ndarray      # (T, 36)
    frames: np.ndarray          # (T,) 0-based video frame numbers
    timestamps: np.ndarray      # (T,) seconds
    metadata: dict
    displacements: np.ndarray | None = None   # (T, n, 3) mm
    path: str = ""

    @property
    def model_hash(self) -> str | None:
        return self.metadata.get("model_hash")

    @property
    def quality(self) -> str | None:
        """The analysis preset the conversion ran with (a result's JSON ``parameters.quality``)."""
        return self.metadata.get("quality") or (self.metadata.get("parameters") or {}).get("quality")


def load_result(path) -> ResultSeries:
    """Read a result ``.npz`` written by ``facsplus convert --result`` (keys: DESIGN.md)."""
    path = Path(path)
    if not path.is_file():
        raise ResultError(f"cannot read result {path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile/pickle/format errors all mean the same to the user
        raise ResultError(f"cannot read result {path}: not a FACS+ result .npz ({exc})") from None
    if "actuations" not in data:
        raise ResultError(f"result {path} has no 'actuations' array")
    a = np.asarray(data["actuations"], dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != N_ACTUATORS:
        raise ResultError(f"result {path}: actuations have shape {a.shape}, expected (T, {N_ACTUATORS})")
    T = a.shape[0]
    if T == 0:
        raise ResultError(f"result {path} has no frames")
    if not np.all(np.isfinite(a)):
        raise ResultError(f"result {path}: actuations are not all finite numbers")
    frames = np.asarray(data.get("frames", np.arange(T)), dtype=np.int64).reshape(-1)
    meta = {}
    if "metadata_json" in data:
        try:
            meta = json.loads(str(data["metadata_json"][()]))
        except (ValueError, TypeError):
            raise ResultError(f"result {path}: metadata_json is not valid JSON") from None
    if "timestamps" in data:
        ts = np.asarray(data["timestamps"], dtype=np.float64).reshape(-1)
    else:
        fps = float(meta.get("video", {}).get("fps") or 30.0)
        ts = frames / fps
    if frames.shape[0] != T or ts.shape[0] != T:
        raise ResultError(f"result {path}: {T} frames of actuations but {frames.shape[0]} frame "
                          f"numbers and {ts.shape[0]} timestamps")
    disp = data.get("displacements")
    if disp is not None and (disp.ndim != 3 or disp.shape[0] != T or disp.shape[2] != 3
                             or not np.all(np.isfinite(disp))):
        raise ResultError(f"result {path}: displacements have shape {disp.shape}, expected "
                          f"({T}, vertices, 3) finite numbers")
    return ResultSeries(actuations=a, frames=frames, timestamps=_fix_timestamps(ts, frames, meta),
                        metadata=meta, displacements=disp, path=str(path))


def _fix_timestamps(ts: np.ndarray, frames: np.ndarray, meta: dict) -> np.ndarray:
    """Decoded timestamps can repeat (variable-rate footage, bad containers): fall back to frame/fps."""
    if ts.shape[0] > 1 and np.all(np.diff(ts) > 0):
        return ts
    fps = float(meta.get("video", {}).get("fps") or 30.0)
    return frames.astype(np.float64) / fps


def as_series(obj) -> ResultSeries:
    """A :class:`ResultSeries` from a result path, a ``ConversionResult`` or a series."""
    if isinstance(obj, ResultSeries):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        return load_result(obj)
    a = np.asarray(obj.actuations, dtype=np.float64)
    frames = np.asarray(getattr(obj, "frames", np.arange(a.shape[0])), dtype=np.int64)
    meta = dict(getattr(obj, "metadata", {}) or {})
    if getattr(obj, "quality", None):             # a ConversionResult
        meta.setdefault("quality", obj.quality)
    ts = np.asarray(getattr(obj, "timestamps", frames / 30.0), dtype=np.float64)
    return ResultSeries(actuations=a, frames=frames, timestamps=_fix_timestamps(ts, frames, meta),
                        metadata=meta, displacements=getattr(obj, "displacements", None))


# --- training and the database -----------------------------------------------------------------
def clip_feature(actuations, timestamps, options: FeatureOptions, *, name: str = "clip"
                 ) -> tuple[np.ndarray, Event]:
    """Feature of a training clip's dominant event; :class:`TrainingError` if it has none."""
    events = detect_events(actuations, timestamps, fit=False)
    ev = dominant_event(events)
    if ev is None:
        raise TrainingError(f"{name}: {NO_EVENT_MESSAGE}; it cannot be used for training",
                            exit_code=1)
    return event_feature(actuations, timestamps, ev, options), ev


def _model_hash() -> str | None:
    try:
        from .facemodel import generic_face
        return generic_face().hash()
    except Exception:   # facemodel not available (yet): the version check still applies
        return None


def train(samples: Iterable[tuple], *, options: FeatureOptions = FeatureOptions(),
          fps: float = 30.0, source: str = "", model_hash: str | None = None,
          quality: str | None = None, names: list[str] | None = None) -> dict:
    """Build a database from ``(actuations, label, subject[, timestamps])`` samples (§7.2).

    Each sample's dominant event gives one feature; a class mean is the normalised mean of its
    features.  Labels must be expression-library names (DESIGN.md).  ``quality``: the analysis
    preset the samples were converted with (``recognize`` converts videos with the same one).
    ``names``: what an error calls each sample (default ``sample <i> (<label>, <subject>)``).
    """
    feats: dict[str, list[np.ndarray]] = {}
    subjects: set[str] = set()
    n = 0
    for i, s in enumerate(samples):
        if len(s) not in (3, 4):
            raise TrainingError(f"sample {i}: expected (actuations, label, subject[, timestamps])")
        a, label, subject = s[0], s[1], s[2]
        label = (label or "").strip() if isinstance(label, str) else label
        if not label:
            raise TrainingError(f"sample {i} (subject {subject!r}) has no label")
        if label not in EXPRESSION_NAMES:
            raise TrainingError(f"sample {i}: unknown label {label!r}; expected one of "
                                f"{', '.join(EXPRESSION_NAMES)}")
        a = np.asarray(a, dtype=np.float64)
        ts = s[3] if len(s) == 4 else np.arange(a.shape[0]) / fps
        f, _ = clip_feature(a, ts, options,
                            name=names[i] if names else f"sample {i} ({label}, {subject})")
        feats.setdefault(label, []).append(f)
        subjects.add(str(subject))
        n += 1
    if n == 0:
        raise TrainingError("the training set is empty: give at least one labelled clip per class")
    classes = [c for c in EXPRESSION_NAMES if c in feats]
    return {"format": DB_FORMAT, "format_version": DB_FORMAT_VERSION,
            "model_version": MODEL_VERSION,
            "model_hash": model_hash if model_hash is not None else _model_hash(),
            "feature": options.as_dict(), "classes": classes,
            "means": {c: [round(float(v), 6) for v in class_mean(np.array(feats[c]))]
                      for c in classes},
            "counts": {c: len(feats[c]) for c in classes},
            "subjects": sorted(subjects), "source": source, "quality": quality}


def save_db(db: dict, path) -> None:
    """Write the database JSON atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # one line per class mean: the file stays readable and diffs stay small
    means = db.get("means", {})
    doc = dict(db, means={c: f"@@{c}@@" for c in means})
    text = json.dumps(doc, indent=1)
    for c, v in means.items():
        text = text.replace(json.dumps(f"@@{c}@@"), json.dumps(v))
    with atomic_open(path, "w") as f:
        f.write(text + "\n")


def validate_db(db, source: str = "database") -> dict:
    """Check a database mapping; :class:`DatabaseError` with one line if it is unusable."""
    if not isinstance(db, dict) or db.get("format") != DB_FORMAT:
        raise DatabaseError(f"{source} is not a FACS+ expression database")
    if db.get("format_version", DB_FORMAT_VERSION) != DB_FORMAT_VERSION:
        raise DatabaseError(f"{source} has format version {db.get('format_version')!r}; this "
                            f"FACS+ reads version {DB_FORMAT_VERSION}: rebuild it with "
                            f"'facsplus train'")
    if str(db.get("model_version")) != MODEL_VERSION:
        raise DatabaseError(f"{source} was built for model version {db.get('model_version')!r}, "
                            f"but this FACS+ has model version {MODEL_VERSION!r}: rebuild it "
                            f"with 'facsplus train'")
    opts = FeatureOptions.from_dict(db.get("feature", {}))
    classes = db.get("classes") or []
    means = db.get("means") or {}
    if not classes:
        raise DatabaseError(f"{source} has no classes")
    for c in classes:
        v = means.get(c)
        if not isinstance(v, list) or len(v) != opts.length:
            raise DatabaseError(f"{source}: class {c!r} has no mean feature of length {opts.length}")
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
            raise DatabaseError(f"{source}: class {c!r} has a mean feature that is not all numbers")
    quality = db.get("quality")
    if quality is not None:
        from .pipeline import QUALITY_PRESETS

        if quality not in QUALITY_PRESETS:
            raise DatabaseError(f"{source} names an unknown analysis preset {quality!r} (expected "
                                f"{' or '.join(QUALITY_PRESETS)})")
    return db


def load_db(path=None) -> dict:
    """Load and validate a database JSON (default: the shipped :data:`DEFAULT_DB`)."""
    path = Path(path) if path is not None else DEFAULT_DB
    try:
        db = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatabaseError(f"cannot read database {path}: no such file", 3) from None
    except (OSError, ValueError) as exc:
        raise DatabaseError(f"cannot read database {path}: {exc}", 3) from None
    return validate_db(db, f"database {path}")


# --- recognition -------------------------------------------------------------------------------
@dataclass
class Recognition:
    """One event of a clip with all classes ranked by score (best first)."""

    event: Event
    start_frame: int
    end_frame: int
    ranking: list[tuple[str, float]]

    @property
    def label(self) -> str:
        return self.ranking[0][0]

    def as_dict(self) -> dict:
        return {"start": self.start_frame, "end": self.end_frame,
                "ranking": [{"class": c, "score": round(float(s), 4)} for c, s in self.ranking]}


def class_matrix(db: dict) -> tuple[list[str], np.ndarray]:
    """(class names, (C, L) matrix of class means)."""
    classes = list(db["classes"])
    return classes, np.array([db["means"][c] for c in classes], dtype=np.float64)


def rank(feature: np.ndarray, db: dict) -> list[tuple[str, float]]:
    """Classes ranked by the dot product of ``feature`` with their means (§7.2, Table 7.1)."""
    classes, M = class_matrix(db)
    scores = M @ np.asarray(feature, dtype=np.float64)
    order = np.argsort(-scores, kind="stable")
    return [(classes[i], float(scores[i])) for i in order]


def recognise(result, db: dict | None = None) -> list[Recognition]:
    """Detect the events of a result (path, ``ConversionResult`` or series) and rank the classes."""
    db = validate_db(db) if db is not None else load_db()
    s = as_series(result)
    opts = FeatureOptions.from_dict(db.get("feature", {}))
    out = []
    for ev in detect_events(s.actuations, s.timestamps):
        f = event_feature(s.actuations, s.timestamps, ev, opts)
        out.append(Recognition(event=ev, start_frame=int(s.frames[ev.start]),
                               end_frame=int(s.frames[ev.end]), ranking=rank(f, db)))
    return out


recognize = recognise


def timeline_markers(recs: list[Recognition], frames: np.ndarray | None = None
                     ) -> list[tuple[str, int]]:
    """Blender timeline markers ``<class>#<k>:<phase>`` at the phase boundaries (issue 7).

    Returns (name, 0-based video frame) pairs (the Blender layer adds 1 for scene frames);
    ``frames`` maps series indices to video frames (default: indices are video frames).
    """
    out = []
    for k, r in enumerate(recs, start=1):
        for phase, i in r.event.boundaries():
            out.append((f"{r.label}#{k}:{phase}", int(frames[i]) if frames is not None else int(i)))
    return out


def leave_one_subject_out(features: np.ndarray, labels: list[str], subjects: list[str],
                          classes: list[str] | None = None) -> tuple[list[str], list[str], list[str]]:
    """Leave-one-subject-out classification of precomputed unit features.

    Returns (true labels, predicted labels, held-out subject) per test clip: every clip of subject
    S is recognised with class means built from all other subjects' clips only.
    """
    F = np.asarray(features, dtype=np.float64)
    labels_a, subj_a = np.asarray(labels), np.asarray(subjects)
    classes = classes or [c for c in EXPRESSION_NAMES if c in set(labels)]
    truth, pred, held = [], [], []
    for s in sorted(set(subjects)):
        train_m = subj_a != s
        M = np.array([class_mean(F[train_m & (labels_a == c)]) for c in classes])
        test_idx = np.flatnonzero(~train_m)
        best = np.argmax(F[test_idx] @ M.T, axis=1)
        truth += labels_a[test_idx].tolist()
        pred += [classes[b] for b in best]
        held += [s] * test_idx.size
    return truth, pred, held


# --- commands (wired into cli.py by the lead) --------------------------------------------------
def _exit_code(exc: BaseException) -> int:
    code = getattr(exc, "exit_code", None)
    if isinstance(code, int):
        return code
    # the conversion pipeline's errors, by name (the same codes as 'facsplus convert')
    name = type(exc).__name__
    if isinstance(exc, (FileNotFoundError, ResultError)) or name in ("VideoError",
                                                                     "LandmarkFileError"):
        return 3
    if name in ("LandmarkError", "PlacementError", "QualityError"):
        return 2
    if name == "NoFaceError":
        return 4
    if name == "ConversionCancelled":
        return 130
    return 1


def _load_clip(video: str, landmarks: str | None, convert: Callable | None,
               quality: str) -> ResultSeries:
    """A result .npz as it is; a video through ``convert(video, landmarks, quality)``."""
    if video.lower().endswith(".npz"):
        return load_result(video)
    if convert is None:
        raise TrainingError(f"{video}: a video needs the conversion pipeline; pass a result .npz "
                            f"instead", exit_code=2)
    if not Path(video).exists():
        raise ResultError(f"cannot read video {video}: no such file")
    return as_series(convert(video, landmarks, quality))


def read_training_list(list_csv) -> list[dict]:
    """Rows of a training list (columns ``video,landmarks,label,subject``; paths relative to it)."""
    path = Path(list_csv)
    try:
        text = path.read_text(encoding="utf-8-sig")      # (a spreadsheet's "CSV UTF-8" has a BOM)
    except OSError as exc:
        raise TrainingError(f"cannot read training list {path}: {exc.strerror or exc}", 3) from None
    except UnicodeDecodeError:
        raise TrainingError(f"cannot read training list {path}: not UTF-8 text (save it as "
                            f"CSV UTF-8)", 3) from None
    reader = csv.DictReader(text.splitlines(), skipinitialspace=True)
    if reader.fieldnames:
        reader.fieldnames = [name.strip() for name in reader.fieldnames]
    rows = list(reader)
    header = set(reader.fieldnames or [])
    missing = [c for c in ("video", "landmarks", "label", "subject") if c not in header]
    if not text.strip():
        raise TrainingError(f"training list {path} is empty: expected a header "
                            f"'video,landmarks,label,subject' and one row per clip")
    if missing:
        raise TrainingError(f"training list {path} lacks the column(s) {', '.join(missing)} "
                            f"(expected video,landmarks,label,subject)")
    if not rows:
        raise TrainingError(f"training list {path} is empty: it has a header but no clips")
    out = []
    for n, row in enumerate(rows, start=2):
        video = (row.get("video") or "").strip()
        label = (row.get("label") or "").strip()
        if not video:
            raise TrainingError(f"training list {path} line {n}: no video")
        if not label:
            raise TrainingError(f"training list {path} line {n}: {video} has no label")
        if label not in EXPRESSION_NAMES:
            raise TrainingError(f"training list {path} line {n}: unknown label {label!r}; expected "
                                f"one of {', '.join(EXPRESSION_NAMES)}")
        lm = (row.get("landmarks") or "").strip()
        base = path.parent
        out.append({"video": str(base / video), "landmarks": str(base / lm) if lm else None,
                    "label": label, "subject": (row.get("subject") or "").strip() or video,
                    "line": n})
    return out


def output_file_problem(path) -> str | None:
    """Why ``path`` cannot take an output file (checked before long work, as ``convert`` does:
    a folder, a folder that does not exist, one without write permission), else None."""
    path = Path(path)
    if path.is_dir():
        return f"cannot write {path}: it is a folder; give a file name"
    if not path.parent.is_dir():
        return f"cannot write {path}: the folder {path.parent} does not exist"
    if not os.access(path.parent, os.W_OK):
        return f"cannot write {path}: permission denied"
    return None


def train_command(list_csv, out_db, *, convert: Callable | None = None, temporal: bool = False,
                  stdout=None, stderr=None) -> int:
    """``facsplus train LIST.csv -o DB.json``: returns the exit code; messages are one line each."""
    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    problem = output_file_problem(out_db)
    if problem:
        print(f"facsplus train: {problem}", file=stderr)
        return 5
    try:
        from .pipeline import analysis_quality

        rows = read_training_list(list_csv)
        quality = analysis_quality()
        samples, hashes, qualities = [], set(), set()
        for row in rows:
            s = _load_clip(row["video"], row["landmarks"], convert, quality)
            samples.append((s.actuations, row["label"], row["subject"], s.timestamps))
            hashes.add(s.model_hash)
            qualities.add(s.quality)
        hashes.discard(None)
        mh = hashes.pop() if len(hashes) == 1 else None
        # (results of unknown or mixed presets: the database cannot say which one to match)
        db = train(samples, options=FeatureOptions(temporal=temporal), model_hash=mh,
                   quality=qualities.pop() if len(qualities) == 1 else None,
                   names=[f"{row['video']} (line {row['line']}, {row['label']})" for row in rows],
                   source=f"trained with 'facsplus train' from {Path(list_csv).name} "
                          f"({len(samples)} clips)")
        save_db(db, out_db)
    except (TrainingError, DatabaseError, ResultError, AnalysisError) as exc:
        print(f"facsplus train: {exc}", file=stderr)
        return 1 if isinstance(exc, AnalysisError) else _exit_code(exc)
    except OSError as exc:
        print(f"facsplus train: cannot write {out_db}: {exc.strerror or exc}", file=stderr)
        return 5
    except Exception as exc:   # the conversion pipeline's own errors (video, face, ...)
        print(f"facsplus train: {exc}", file=stderr)
        return _exit_code(exc)
    counts = ", ".join(f"{c} {n}" for c, n in db["counts"].items())
    print(f"trained {sum(db['counts'].values())} clips of {len(db['subjects'])} subjects "
          f"({counts}) -> {out_db}", file=stdout)
    return 0


def format_recognitions(recs: list[Recognition]) -> str:
    """Human-readable listing: each event's 0-based inclusive frames and every class ranked."""
    if not recs:
        return NO_EVENT_MESSAGE + "\n"
    lines = []
    for k, r in enumerate(recs, start=1):
        lines.append(f"event {k}: frames {r.start_frame}-{r.end_frame}: {r.label}")
        lines += [f"  {c:<12s} {s:6.3f}" for c, s in r.ranking]
    return "\n".join(lines) + "\n"


def recognize_command(path, *, landmarks=None, db=None, as_json: bool = False,
                      convert: Callable | None = None, stdout=None, stderr=None) -> int:
    """``facsplus recognize VIDEO|RESULT.npz [--landmarks F] [--db DB] [--json]``.

    With ``as_json`` stdout gets only ``{"events": [{"start", "end", "ranking": [{"class",
    "score"}]}]}``; notes (e.g. "no expression event found") go to stderr.  A clip without an event
    is not an error (exit 0, empty list).
    """
    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    try:
        from .pipeline import ANALYSIS_QUALITY

        database = load_db(db)
        if landmarks and str(path).lower().endswith(".npz"):
            print("facsplus recognize: note: --landmarks is not used: a result .npz holds its "
                  "own placement", file=stderr)
        # Videos are converted with the preset the database was built with (like with like).
        quality = database.get("quality") or ANALYSIS_QUALITY
        series = _load_clip(str(path), landmarks, convert, quality)
        recs = recognise(series, database)
    except (DatabaseError, ResultError, TrainingError, AnalysisError) as exc:
        print(f"facsplus recognize: {exc}", file=stderr)
        return 1 if isinstance(exc, AnalysisError) else _exit_code(exc)
    except Exception as exc:
        print(f"facsplus recognize: {exc}", file=stderr)
        return _exit_code(exc)
    mh, dbh = series.model_hash, database.get("model_hash")
    if mh and dbh and mh != dbh:
        print(f"facsplus recognize: note: the database was trained on face model {dbh[:12]}, "
              f"this result uses {mh[:12]}", file=stderr)
    if series.quality and database.get("quality") and series.quality != database["quality"]:
        print(f"facsplus recognize: note: the database was built with the "
              f"'{database['quality']}' analysis, this result with '{series.quality}'", file=stderr)
    if as_json:
        json.dump({"events": [r.as_dict() for r in recs]}, stdout)
        stdout.write("\n")
        if not recs:
            print(f"facsplus recognize: {NO_EVENT_MESSAGE}", file=stderr)
    else:
        stdout.write(format_recognitions(recs))
    return 0


def basis_command(results, out, *, modes: np.ndarray | None = None, k: int = 20,
                  stdout=None, stderr=None) -> int:
    """``facsplus basis RESULT.npz... -o BASIS.npz``: PCA of observed deformations (§6.1.1).

    Writes ``components (3n, k)``, ``variance``, ``explained`` and, when a modal basis is available
    (``modes`` or the physics of the results' face model), ``principal_angles_deg`` and
    ``pc_energy_in_modes``; prints the variance explained per component.
    """
    from .analysis import compare_with_modes, deformation_basis
    from .cache import atomic_save_npz

    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    problem = output_file_problem(out)
    if problem:
        print(f"facsplus basis: {problem}", file=stderr)
        return 5
    try:
        if not results:
            raise ResultError("give at least one result .npz")
        series = [load_result(r) for r in results]
        for s in series:
            if s.displacements is None:
                raise ResultError(f"result {s.path} has no 'displacements' array")
        basis = deformation_basis([s.displacements for s in series], k=k)
    except ResultError as exc:
        print(f"facsplus basis: {exc}", file=stderr)
        return 3
    except AnalysisError as exc:
        print(f"facsplus basis: {exc}", file=stderr)
        return 1
    arrays = {"components": basis.components.astype(np.float32), "variance": basis.variance,
              "explained": basis.explained, "n_frames": np.int64(basis.n_frames)}
    if modes is None:
        modes = _physics_modes(series[0].model_hash, basis.components.shape[0])
    if modes is not None:
        data = np.concatenate([np.asarray(s.displacements).reshape(len(s.actuations), -1)
                               for s in series])
        cmp = compare_with_modes(basis, modes, data=data)
        arrays["principal_angles_deg"] = cmp["principal_angles_deg"]
        arrays["pc_energy_in_modes"] = cmp["pc_energy_in_modes"]
        arrays["data_energy_in_modes"] = np.float64(cmp.get("data_energy_in_modes", np.nan))
    else:
        print("facsplus basis: note: no modal basis available for this face model; "
              "the comparison with the modes is skipped", file=stderr)
    try:
        atomic_save_npz(out, **arrays)
    except OSError as exc:
        print(f"facsplus basis: cannot write {out}: {exc.strerror or exc}", file=stderr)
        return 5
    cum = np.cumsum(basis.explained)
    print(f"FACS+ basis from {basis.n_frames} frames of {len(series)} result(s) -> {out}",
          file=stdout)
    for i, (e, c) in enumerate(zip(basis.explained, cum), start=1):
        line = f"  PC{i:<3d} {100 * e:6.2f} %  (cumulative {100 * c:6.2f} %)"
        if "pc_energy_in_modes" in arrays:
            line += f"  in modal subspace {100 * arrays['pc_energy_in_modes'][i - 1]:5.1f} %"
        print(line, file=stdout)
    return 0


def _physics_modes(model_hash: str | None, dofs: int) -> np.ndarray | None:
    """The physics modes of the generic face if it is the results' model (None if unavailable)."""
    try:
        from .facemodel import generic_face
        from .physics import face_physics
        model = generic_face()
        if model_hash and model.hash() != model_hash:
            return None
        modes = np.asarray(face_physics(model).modes)
        return modes if modes.shape[0] == dofs else None
    except Exception:
        return None
