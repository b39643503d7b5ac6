"""The conversion: video → placement → flow → estimation → per-frame result (no bpy).

This is what ``facsplus convert`` and the *Analyze* operator run (DESIGN.md "The pipeline").  It
streams: frames are decoded in a background thread into a short queue while the tracker works on
the previous one, so memory stays constant in the number of frames apart from the outputs.
"""
from __future__ import annotations

import copy
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import MODEL_VERSION
from .actuators import ACTUATOR_IDS, LANDMARK_NAMES, MUSCLE_PARTS, N_ACTUATORS
from .landmarks import LandmarkSet, parse_landmarks
from .video import VideoError, VideoInfo, probe_video, read_frames, to_gray


class QualityError(ValueError):
    """An unknown analysis preset (``FACSPLUS_QUALITY`` or the ``quality`` argument)."""


#: Analysis presets: analysis-by-synthesis passes per frame and the working resolution (the
#: face's larger side, px; larger faces are analysed on downscaled frames, see
#: ``estimation.WorkingScale``).  ``fast`` (the default of ``convert`` and Analyze) runs one pass on
#: faces of up to 200 px: the whole ``convert`` runs at over 60 frames/s on a 2-core machine
#: where OpenCV's DIS medium alone takes 10.4 s for the benchmark's 480 frames (47.6 where it takes
#: 15.2 s).  ``accurate`` iterates up to four passes at up to 320 px, about 11 times slower, for
#: small or fast local motions (figures in BENCHMARKS.md, "End to end" and "Round trip").
#: Below ~170 px a raised brow is lost in one pass (round trip raise_brow 0.44 px at 175 px,
#: 0.77 px at 165 px, 0.39 px at 200 px, measured with the σ 7 window), hence 200.
#: Both narrow the finest flow level's window (σ 5 px instead of 7: the window sums of the strided
#: finest level then span 3 instead of 5 solution-grid pixels, effective σ ≈ 4.6 instead of 8 px)
#: and let the parts of one muscle share half of their sparsity prior
#: (``EstimatorOptions.sparsity_groups``): the narrower window resolves the lids' and inner brows'
#: motion, and the shared prior keeps the orbicularis oculi's two nearly collinear parts from
#: flipping under it (``accurate``, two passes: mean landmark RMS 0.283 → 0.261 px, vertices 0.301 →
#: 0.277 px; on two other noise/head-motion seeds 0.277 → 0.258 and 0.289 → 0.256 px; figures in
#: ``ModalEstimator.feedforward``); ``accurate`` also takes six steps to invert its synthesis warp
#: (anger's squeezed lids).
#: In ``fast`` (one pass; measured on the round trip's exact clips, three noise/head-motion seeds,
#: perturbed rows) the pair took anger's landmarks from 0.88 / 0.88 / 0.90 to 0.68 / 0.63 / 0.71 px
#: and its brows' correlation from 0.88 / 0.89 / 0.87 to 0.93 / 0.93 / 0.92 (the goal is 0.9),
#: lowered the other cases' landmarks and vertices, or moved them by at most 0.01 px, but for the
#: combination's landmarks (0.39 → 0.42, 0.40 → 0.41, 0.40 → 0.41 px); smile's cheek & chin
#: crosstalk rose on two seeds (0.03 → 0.17, 0.05 → 0.17; 0.06 → 0.03 on the third): with a sharper
#: measurement the fit moves towards the exact fit's 0.45 (the buccinator imitating a moved
#: zygomatic).  Time a frame: about 2 % more (the narrower window's noisier flow takes more robust
#: re-weighting passes).  The real clip's mouth corners against a Lucas–Kanade track
#: (``scripts/real_footage_check.py``): mean 3.84 → 3.78 px, 95th percentile 6.30 → 5.96, max
#: 6.94 → 6.97.  The flow's edge-aware windows (``flow.DEFAULTS["edge"]``) took
#: the round trip's anger further (0.54 px) but the real clip's corners the other way (95th
#: percentile 9.60 px, max 11.03; 78 clipped actuations against 23), so neither preset uses them.
#: ``accurate`` refines each flow variationally (``flow_options["refine"]``, smoothness α = 10;
#: ``solver.flow`` docstring): anger's landmarks 0.35 → 0.30 px (three seeds: 0.342 → 0.290,
#: 0.351 → 0.296 px), every other perturbed row within 0.01 px or better, the same-model rows
#: unchanged or better; the real clip's laugh reads the same (zygomatic ratio 56×, clipped
#: actuations 26 → 28; mouth corners mean 3.69 → 3.64 px, 95th percentile 5.87 → 6.07).
#: α = 5 went further on anger (0.28 px) but read the laugh with a third less zygomatic and twice
#: the clipped actuations.  Not in ``fast``: one refinement per pass costs about as much as a
#: third of the pass, which the 60 frames/s goal has no room for.
#: ``accurate`` also measures each frame once more for its reported displacements
#: (``TrackerOptions.residual_pass``; the actuations do not change): disgust's vertices 0.252 →
#: 0.237 px, anger's 0.296 → 0.286 (three seeds: disgust 0.252 / 0.252 / 0.246 → 0.237 / 0.237 /
#: 0.232), for one more synthesis and flow a frame.
#: ``accurate`` calibrates each linear muscle's insertion to the face (``calibrate_insertions``):
#: the shape keys are the generic responses with the calibrated shifts.  Round trip, perturbed
#: landmarks px: raise_brow 0.330 → 0.287, the combination 0.334 → 0.290, disgust 0.321 → 0.277,
#: the smile 0.257 → 0.237; crosstalk: the left-only smile's buccinator 0.17 → 0.08, the
#: combination's 0.15 → 0.08, the smile's 0.20 → 0.16 (three seeds: 11 → 10 goals missed).  The
#: calibrated shifts point where the generator moved the active insertions (cosine ≥ 0.9 for 15
#: of the 20 active linear muscles of four cases).  Real clip: the mouth corners 3.56 → 2.50 px
#: from a Lucas–Kanade track on average (95th percentile 5.55 → 6.02).  Not in ``fast``: about
#: 3 ms a frame, which its 60 frames/s goal has no room for.
#: ``accurate`` iterates its passes until one moves the estimate less than 0.03 px (at most four;
#: was two, stopping at 0.1 px): the iterated correction had not converged on anger's inner brows.
#: Round trip, perturbed, three noise/head-motion seeds: anger's landmarks 0.330 / 0.313 / 0.314 →
#: 0.279 / 0.267 / 0.258 px, its vertices 0.283 / 0.261 / 0.277 → 0.270 / 0.247 / 0.264; goals
#: missed 5 → 3; 3.6 passes a frame on average instead of 2.0, the analysis about 40 % longer.
#: The real clip's laugh takes all four (its analysis 1.7× longer; ``convert`` 4.47 → 7.36 times
#: the time of DIS medium alone on its frames): zygomatic ratio 28.5 → 27.8×, clipped actuations
#: 21 → 23, mouth corners against Lucas–Kanade mean 3.58 → 4.10 px (95th percentile 7.43 → 7.56).
QUALITY_PRESETS = {
    "accurate": {"iterations": 4, "iteration_tol_px": 0.03, "max_face_px": 320.0, "warp_iterations": 6,
                 "residual_pass": True,
                 "calibrate_insertions": True,
                 "flow_options": {"edge": None, "sigma": (5.0, 7.0), "refine": 10.0},
                 "estimator": {"sparsity_groups": MUSCLE_PARTS, "sparsity_group_share": 0.5}},
    "fast": {"iterations": 1, "max_face_px": 200.0,
             "flow_options": {"edge": None, "sigma": (5.0, 7.0)},
             "estimator": {"sparsity_groups": MUSCLE_PARTS, "sparsity_group_share": 0.5}},
}
DEFAULT_QUALITY = "fast"
#: The preset of the analysis commands (``train``, ``recognize``) unless ``$FACSPLUS_QUALITY`` says
#: otherwise: a database records the preset its clips were converted with and ``recognize`` converts
#: with that one, so features are compared like with like (the shipped database: ``accurate``).
ANALYSIS_QUALITY = "accurate"

#: Blender's extension preferences (``set_preferences``): used when the environment says nothing.
_preferred: dict = {}


def set_preferences(*, quality: str | None = None, threads: int | None = None) -> None:
    """Defaults from Blender's extension preferences.  ``$FACSPLUS_QUALITY`` and
    ``$FACSPLUS_THREADS``, when set, still win (a shell's ``blender --command facsplus`` run does
    what the variables say, whatever the preferences are)."""
    if quality is not None:
        _preferred["quality"] = _check_quality(quality)
    if threads is not None:
        _preferred["threads"] = max(1, int(threads))


def clear_preferences() -> None:
    """Forget Blender's preferences (the extension is being disabled)."""
    _preferred.clear()


def _check_quality(name: str) -> str:
    name = str(name).strip().lower()
    if name not in QUALITY_PRESETS:
        raise QualityError(f"unknown quality {name!r} (FACSPLUS_QUALITY): use "
                           + " or ".join(QUALITY_PRESETS))
    return name


def quality_preset(name: str | None = None) -> tuple[str, dict]:
    """``(name, options)`` of a preset: ``name``, else ``$FACSPLUS_QUALITY``, else the Blender
    preference, else :data:`DEFAULT_QUALITY`."""
    name = _check_quality(name or os.environ.get("FACSPLUS_QUALITY") or _preferred.get("quality")
                          or DEFAULT_QUALITY)
    return name, copy.deepcopy(QUALITY_PRESETS[name])      # (nested option dicts: not shared)


def analysis_quality() -> str:
    """The preset ``train`` converts with: ``$FACSPLUS_QUALITY``, else :data:`ANALYSIS_QUALITY`."""
    return _check_quality(os.environ.get("FACSPLUS_QUALITY") or ANALYSIS_QUALITY)


class ConversionCancelled(Exception):
    """The user cancelled (ESC in Blender, Ctrl-C in a shell)."""


class PlacementError(ValueError):
    """The requested frame range does not fit the placement frame."""


@dataclass
class ConversionResult:
    video: VideoInfo
    frames: np.ndarray
    timestamps: np.ndarray
    actuations: np.ndarray
    modal: np.ndarray
    landmarks_px: np.ndarray
    pose: np.ndarray
    innovation: np.ndarray
    confidence: np.ndarray
    success: np.ndarray
    placement: object = None
    model: object = None
    physics: object = None
    landmarks: LandmarkSet | None = None
    timings: dict = field(default_factory=dict)
    auto_placed: bool = False
    clipped_actuations: int = 0
    quality: str = DEFAULT_QUALITY
    requested_end: int | None = None      # the range's last frame as asked for
    # (T, n, 3) mm as read from a result file; a conversion keeps only its residual (below)
    stored_displacements: np.ndarray | None = None
    # What the tracker's displacements add to U a at its residual vertices (FaceTracker.residual_idx,
    # .residual_mm)
    residual_vertices: np.ndarray | None = None      # (v,) vertex indices
    residual_mm: np.ndarray | None = None            # (T, v, 2) float16 mm
    # With the insertions calibrated to the face (TrackerOptions.calibrate_insertions): each linear
    # muscle's insertion shift (36, 2; fraction of its length in x, y) and the static responses it
    # gives (3n, 36 mm per unit actuation) — the .blend's shape keys; None: the model's own.
    insertion_shift: np.ndarray | None = None
    muscle_responses: np.ndarray | None = None

    @property
    def responses(self) -> np.ndarray | None:
        """(3n, 36) the static responses ``U`` of this result's shape keys."""
        if self.muscle_responses is not None:
            return self.muscle_responses
        return None if self.physics is None else self.physics.U

    @property
    def displacements(self) -> np.ndarray | None:
        """(T, n, 3) mm vertex displacements as the tracker reported them: ``U a`` (the static
        responses the shape keys hold) plus the measured motion they do not explain at the
        measured vertices.  A conversion keeps only the latter, in half precision (4.5 kB a frame
        instead of 15 kB: 0.5 GB for an hour of video at 30 frames/s), and derives the rest from
        the actuations on demand."""
        if self.stored_displacements is not None:
            return self.stored_displacements
        if self.responses is None:
            return None
        a = np.asarray(self.actuations, dtype=np.float32)
        U = np.asarray(self.responses, dtype=np.float32)
        d = (a @ U.T).reshape(len(a), -1, 3)
        if self.residual_mm is not None:
            d[:, self.residual_vertices, :2] += self.residual_mm.astype(np.float32)
        return d

    @property
    def frames_failed(self) -> int:
        return int(np.count_nonzero(~np.asarray(self.success, dtype=bool)))

    @property
    def ended_early(self) -> bool:
        """The stream stopped decoding before the requested end (a damaged or cut-off file, or a
        container that claims more frames than it holds): the outputs cover what decoded."""
        return self.requested_end is not None and int(self.frames[-1]) < self.requested_end

    def early_end_notice(self) -> str | None:
        """One line for the user when :attr:`ended_early`, else ``None``."""
        if not self.ended_early:
            return None
        return (f"the video stopped decoding after frame {int(self.frames[-1])}, short of the range's "
                f"end {self.requested_end} (a damaged or cut-off file, or a container counting frames "
                f"it does not hold): the outputs cover frames {int(self.frames[0])}..{int(self.frames[-1])}")


ProgressFn = Callable[[int, int, float], None]


def _set_threads() -> None:
    """OpenCV threads outside the tracking loop (``$FACSPLUS_THREADS``, else Blender's preference):
    automatic placement, the video probe.  The loop itself runs on one thread."""
    value = os.environ.get("FACSPLUS_THREADS") or _preferred.get("threads")
    if value:
        import cv2

        cv2.setNumThreads(max(1, int(value)))


class SingleThreadedTracking:
    """Run the tracking loop with OpenBLAS and OpenCV on one thread, then restore both.

    ``with SingleThreadedTracking(): tracker.step(...)`` is also how a caller of the streaming
    API (:class:`solver.estimation.FaceTracker`) gets the command line's numbers: a BLAS summing
    over two threads rounds differently, and the sparse feed-forward and the iterated passes
    can carry a last-digit difference into another local solution (measured on the real laugh:
    up to 0.04 in an actuation, 0.4 px in a landmark).

    The tracker's linear algebra is small (k = 56 … 112, 2254 × 56 products) and runs once or
    more per frame: a second BLAS thread only adds hand-off latency and competes with OpenCV's
    threads and the decoder (measured: estimation 75 → 140 ms/frame with two BLAS threads on the
    loaded 2-core machine).  Likewise OpenCV's own threads on the face box's small images
    (``bench_convert``: 15.0 and 15.1 frames/s with one and two OpenCV threads at load 1, 20 and
    14 frames/s at load 5); the second core decodes the video instead.  numpy and scipy
    each bundle an OpenBLAS; both are pinned through their exported ``*_set_num_threads`` (what
    threadpoolctl does).  Elsewhere (no OpenBLAS found in the process's maps, e.g. not Linux)
    only OpenCV is pinned.
    """

    _SETTERS = ("openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads")
    _GETTERS = ("openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads")

    def __init__(self):
        self._restore = []

    def _libraries(self):
        import ctypes
        import numpy  # noqa: F401  (load the bundled libraries first)
        import scipy.linalg  # noqa: F401
        try:
            with open("/proc/self/maps") as fh:
                paths = {line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line}
        except OSError:
            return []
        libs = []
        for path in sorted(paths):
            try:
                libs.append(ctypes.CDLL(path))
            except OSError:
                continue
        return libs

    def __enter__(self):
        import cv2
        self._cv_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        for lib in self._libraries():
            for set_name, get_name in zip(self._SETTERS, self._GETTERS):
                setter, getter = getattr(lib, set_name, None), getattr(lib, get_name, None)
                if setter is None or getter is None:
                    continue
                previous = int(getter())
                setter(1)
                self._restore.append((setter, previous))
                break
        return self

    def __exit__(self, *exc):
        import cv2
        cv2.setNumThreads(self._cv_threads)
        for setter, previous in self._restore:
            setter(max(1, previous))
        self._restore = []
        return False


def auto_landmarks(video: VideoInfo, frame: int) -> LandmarkSet:
    """Automatic placement (Haar cascades) on ``frame``; raises ``placement.NoFaceError``."""
    from .placement import detect_landmarks

    for index, _, bgr in read_frames(video.path, start=frame, end=frame):
        points = detect_landmarks(to_gray(bgr))
        return parse_landmarks({"frame": index, "image_size": list(video.image_size),
                                "points": {k: [float(x), float(y)] for k, (x, y) in points.items()}},
                               video.image_size, source="automatic placement")
    raise VideoError(f"frame {frame} does not decode: {video.path}")


def _decoder(path: str, start: int, end: int | None, out: queue.Queue, stop: threading.Event,
             timing: dict, prepare: Callable[[np.ndarray], np.ndarray] = lambda gray: gray) -> None:
    """Decode, convert to grey and ``prepare`` (the working-scale resize) off the tracking thread."""
    try:
        t0 = time.perf_counter()
        for item in read_frames(path, start, end):
            index, ts, bgr = item
            gray = prepare(to_gray(bgr))
            timing["decode"] += time.perf_counter() - t0
            while not stop.is_set():
                try:
                    out.put((index, ts, gray), timeout=0.1)
                    break
                except queue.Full:
                    continue
            if stop.is_set():
                return
            t0 = time.perf_counter()
        out.put(None)
    except BaseException as exc:  # hand decoder failures to the consumer
        out.put(exc)


def run_conversion(video_path, landmarks: LandmarkSet | None = None, start: int | None = None,
                   end: int | None = None, *, progress: ProgressFn | None = None,
                   cancel: threading.Event | None = None, tracker_options: dict | None = None,
                   video: VideoInfo | None = None, quality: str | None = None) -> ConversionResult:
    """Analyse ``video_path`` from the placement frame to ``end`` (inclusive); report ``start..end``.

    Thesis pipeline of Figure 5-11: the face is placed on the landmark frame F (§5.2; taken as
    neutral), then each following frame's flow in the face box drives the Kalman/LQR tracker (§5.4).
    ``start`` defaults to F; earlier than F is an error; later tracks from F and reports from
    ``start``.  Without ``landmarks`` the face is placed automatically on frame ``start`` (or 0).
    ``quality`` names a :data:`QUALITY_PRESETS` entry (default: :func:`quality_preset`'s, i.e.
    ``$FACSPLUS_QUALITY``, the Blender preference or ``fast``); ``tracker_options`` override single
    ``FaceTracker`` options on top of it.
    """
    from .estimation import FaceTracker, WorkingScale
    from .facemodel import generic_face
    from .physics import face_physics
    from .placement import fit_face

    quality, preset = quality_preset(quality)
    options = {**preset, **(tracker_options or {})}
    max_face_px = options.pop("max_face_px", None)
    _set_threads()
    timings = {"decode": 0.0, "placement": 0.0, "flow": 0.0, "estimation": 0.0}
    t_total = time.perf_counter()
    video = video or probe_video(video_path)
    last = video.frames - 1
    end = last if end is None else min(int(end), last)
    auto = landmarks is None
    t0 = time.perf_counter()
    if auto:
        landmarks = auto_landmarks(video, 0 if start is None else int(start))
    elif tuple(landmarks.image_size) != video.image_size:
        raise PlacementError(f"landmarks are for a {landmarks.image_size[0]}x{landmarks.image_size[1]}"
                             f" image but the video is {video.width}x{video.height}")
    first = landmarks.frame
    if first > last:
        raise PlacementError(f"the landmarks are placed on frame {first}, past the video's last "
                             f"frame {last}")
    start = first if start is None else int(start)
    if start < first:
        raise PlacementError(f"--start {start} is before the landmark frame {first}")
    if first > end or start > end:
        raise PlacementError(f"the range {start}..{end} is empty (the video has {video.frames} frames)")

    model = generic_face()
    physics = face_physics(model)
    placement = fit_face(model, landmarks.points, video.image_size, frame=first)
    working = WorkingScale(placement, max_face_px)
    timings["placement"] = time.perf_counter() - t0

    n_total = end - start + 1
    k = physics.modes.shape[1]
    frames = np.empty(n_total, np.int64)
    timestamps = np.empty(n_total)
    actuations = np.zeros((n_total, N_ACTUATORS), np.float32)
    modal = np.zeros((n_total, k), np.float32)
    landmarks_px = np.zeros((n_total, len(LANDMARK_NAMES), 2), np.float32)
    pose = np.zeros((n_total, 4), np.float64)
    innovation = np.zeros(n_total, np.float32)
    confidence = np.zeros(n_total, np.float32)
    success = np.zeros(n_total, bool)
    residual = None                      # (n_total, v, 2) once the tracker exists
    shifts = None                        # (n_total, 36, 2) with calibrate_insertions

    frames_q: queue.Queue = queue.Queue(maxsize=8)
    stop = threading.Event()
    decoder = threading.Thread(target=_decoder, name="facsplus-decode", daemon=True,
                               args=(video.path, first, end, frames_q, stop, timings, working.frame))
    decoder.start()
    tracker = None
    row = 0
    t_loop = time.perf_counter()
    blas = SingleThreadedTracking().__enter__()
    try:
        while True:
            if cancel is not None and cancel.is_set():
                raise ConversionCancelled("cancelled")
            try:
                item = frames_q.get(timeout=0.1)
            except queue.Empty:
                continue
            if item is None:
                break
            if isinstance(item, BaseException):
                raise item
            index, ts, gray = item
            t0 = time.perf_counter()
            if tracker is None:
                tracker = FaceTracker(model, physics, working.placement, gray, video.fps, **options)
                if tracker.o.residual_motion:
                    residual = np.zeros((n_total, len(tracker.residual_idx), 2), np.float16)
                if tracker.insertion_shift is not None:
                    shifts = np.zeros((n_total, N_ACTUATORS, 2), np.float32)
                result = None
            else:
                result = working.result(tracker.step(gray))
            step_time = time.perf_counter() - t0
            flow_time = getattr(tracker, "last_flow_seconds", 0.0) if result is not None else 0.0
            timings["flow"] += flow_time
            timings["estimation"] += step_time - flow_time
            if index < start:
                continue
            frames[row], timestamps[row] = index, ts
            if result is None:  # the placement frame is neutral by definition
                landmarks_px[row] = placement.project(placement.vertices[[model.landmarks[n] for n in LANDMARK_NAMES]])
                pose[row] = (0.0, 0.0, 1.0, 0.0)
                confidence[row], success[row] = 1.0, True
            else:
                actuations[row] = result.actuations
                modal[row] = result.modal
                landmarks_px[row] = result.landmarks_px
                pose[row] = result.pose
                innovation[row] = result.innovation
                confidence[row] = result.confidence
                success[row] = result.success
                if residual is not None and tracker.residual_mm is not None:
                    residual[row] = tracker.residual_mm
                if shifts is not None:
                    shifts[row] = result.insertion_shift
            row += 1
            if progress is not None:
                elapsed = time.perf_counter() - t_loop
                progress(row, n_total, row / elapsed if elapsed > 0 else 0.0)
    finally:
        blas.__exit__(None, None, None)
        stop.set()
        decoder.join(timeout=2.0)
    if row == 0:
        raise VideoError(f"no frame in {start}..{end} decodes: {video.path}")
    sl = slice(0, row)  # a stream that ends early keeps what decoded
    shift = responses = None
    if shifts is not None:
        # Every frame as the final calibration's shape keys show it (the frames before it was
        # complete were reported with the shifts of their time); the displacements at the
        # measured vertices stay as reported.
        landmarks_px[sl] = tracker.recalibrated_landmarks(landmarks_px[sl], actuations[sl], pose[sl],
                                                          shifts[sl], scale=1.0 / working.s)
        if residual is not None:
            residual[sl] = tracker.recalibrated_residual(residual[sl], actuations[sl], shifts[sl])
        shift, responses = tracker.insertion_shift, tracker.muscle_responses.copy()
    timings["total"] = time.perf_counter() - t_total
    return ConversionResult(
        video=video, frames=frames[sl], timestamps=timestamps[sl], actuations=actuations[sl],
        modal=modal[sl], landmarks_px=landmarks_px[sl],
        pose=pose[sl], innovation=innovation[sl], confidence=confidence[sl], success=success[sl],
        placement=placement, model=model, physics=physics, landmarks=landmarks, timings=timings,
        auto_placed=auto, clipped_actuations=int(getattr(tracker, "clipped_count", 0)), quality=quality,
        requested_end=int(end),
        residual_vertices=None if residual is None else tracker.residual_idx.copy(),
        residual_mm=None if residual is None else residual[sl],
        insertion_shift=shift, muscle_responses=responses)


def metadata(result: ConversionResult, *, facsplus_version: str, blender_version: str | None,
             parameters: dict | None = None) -> dict:
    """The JSON document of DESIGN.md "Output files"."""
    return {
        "facsplus_version": facsplus_version,
        "blender_version": blender_version,
        "model_hash": result.model.hash() if result.model is not None else None,
        "model_version": MODEL_VERSION,
        "video": result.video.as_dict(),
        "landmarks": result.landmarks.as_dict() if result.landmarks is not None else None,
        "range": [int(result.frames[0]), int(result.frames[-1])],
        "parameters": {"auto_placed": result.auto_placed, "quality": result.quality,
                       "actuators": list(ACTUATOR_IDS),
                       # the calibrated insertions: {linear muscle: [x, y]} as fractions of its
                       # length (x = subject's left, y = up); what the shape keys were built with
                       "insertion_shift": None if result.insertion_shift is None else {
                           a: [round(float(x), 6), round(float(y), 6)]
                           for a, (x, y) in zip(ACTUATOR_IDS, result.insertion_shift) if x or y},
                       **(parameters or {})},
        "timings_s": {k: round(float(result.timings.get(k, 0.0)), 4)
                      for k in ("decode", "flow", "estimation", "keyframes", "save", "total")},
        "frames_failed": result.frames_failed,
        "clipped_actuations": result.clipped_actuations,
    }


def _sidecar_insertion_shift(csv_path: str, model) -> np.ndarray | None:
    """(36, 2) the insertion shifts in the JSON beside a CSV (same stem, as ``convert`` names its
    outputs), when it is this face model's; None otherwise (the model's own responses)."""
    import json
    side = os.path.splitext(csv_path)[0] + ".json"
    try:
        with open(side, encoding="utf-8") as f:
            meta = json.load(f)
        table = (meta.get("parameters") or {}).get("insertion_shift")
        if not table or meta.get("model_hash") != model.hash():
            return None
        shift = np.zeros((N_ACTUATORS, 2))
        for name, (x, y) in table.items():
            shift[ACTUATOR_IDS.index(name)] = (float(x), float(y))
        return shift
    except (OSError, ValueError, TypeError, AttributeError):
        return None


class ResultFileError(ValueError):
    """A result file that is not a FACS+ result (or is from another face model)."""


def _placement_from_arrays(z, n_vertices: int):
    from .placement import Placement

    scale, roll, tx, ty = (float(v) for v in z["placement_similarity"])
    vertices = np.asarray(z["placement_vertices"], dtype=np.float64)
    if vertices.shape != (n_vertices, 3):
        raise ResultFileError("the result's face mesh does not match this version's generic face")
    size = tuple(int(s) for s in z["placement_image_size"])
    return Placement(frame=int(z["placement_frame"]), image_size=size, scale=scale, roll_deg=roll,
                     translation=np.array([tx, ty]), vertices=vertices, landmarks_px={})


def load_result(path, image_size=None) -> ConversionResult:
    """Read a ``--result`` archive or a CSV of a shell run back into a :class:`ConversionResult`.

    The ``.npz`` restores the exact placement.  A CSV holds no mesh: when its first row is the
    placement frame (neutral: pose identity, all actuations 0) and ``image_size`` (the video's
    (width, height), e.g. from Blender's clip) is given, the face is fitted again to that row's
    landmarks — the same deterministic fit, so the same mesh; otherwise ``placement`` is ``None``
    and the caller keeps the face already in the scene.  The calibrated insertions (``accurate``)
    are in the ``.npz``; for a CSV, in the JSON beside it with the same stem (``convert``'s
    naming), else the shape keys are the model's own.
    """
    import json
    import zipfile

    from .facemodel import generic_face
    from .outputs import RESULT_ARRAYS, read_csv
    from .physics import calibrated_responses, face_physics
    from .placement import fit_face

    path = os.fspath(path)
    if not os.path.exists(path):
        raise ResultFileError(f"no such result file: {path}")
    model = generic_face()
    n = model.vertices.shape[0]
    if path.lower().endswith(".npz"):
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["metadata_json"]))
                arrays = {k: z[k] for k in RESULT_ARRAYS}
                arrays["stored_displacements"] = arrays.pop("displacements")
                if meta.get("model_hash") not in (None, model.hash()):
                    raise ResultFileError(f"{os.path.basename(path)} was made with another face model "
                                          f"(model_hash {str(meta.get('model_hash'))[:12]}...)")
                placement = _placement_from_arrays(z, n)
                shift = (np.asarray(z["insertion_shift"], dtype=np.float64)
                         if "insertion_shift" in z.files else None)
                if shift is not None and shift.shape != (N_ACTUATORS, 2):
                    raise ResultFileError(f"{os.path.basename(path)}: insertion_shift has shape {shift.shape}")
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
            if isinstance(exc, ResultFileError):
                raise
            raise ResultFileError(f"{os.path.basename(path)}: not a FACS+ result archive") from None
        landmarks = parse_landmarks(meta["landmarks"]) if meta.get("landmarks") else None
        physics = face_physics(model)
        responses = None
        if shift is not None:
            responses = calibrated_responses(model, physics, shift)  # (the .npz's shape keys)
        return ConversionResult(video=VideoInfo(**meta["video"]), placement=placement, model=model,
                                physics=physics, landmarks=landmarks,
                                clipped_actuations=int(meta.get("clipped_actuations", 0)),
                                insertion_shift=shift, muscle_responses=responses, **arrays)
    try:
        cols = read_csv(path)
    except (OSError, ValueError) as exc:
        name = os.path.basename(path)
        why = str(exc).removeprefix(f"{name}: ")          # (read_csv names the file itself)
        if why.startswith("not a FACS+ CSV"):
            raise ResultFileError(f"{name}: not a FACS+ result .npz or CSV"
                                  f"{why.removeprefix('not a FACS+ CSV')}") from None
        raise ResultFileError(f"{name}: not a FACS+ result ({why})") from None
    T = len(cols["frame"])
    acts = np.column_stack([cols[f"act_{a}"] for a in ACTUATOR_IDS])
    lms = np.stack([np.column_stack([cols[f"lm_{nm}_x"], cols[f"lm_{nm}_y"]]) for nm in LANDMARK_NAMES], 1)
    pose = np.column_stack([cols["pose_tx"], cols["pose_ty"], cols["pose_scale"], cols["pose_roll"]])
    physics = face_physics(model)
    shift = _sidecar_insertion_shift(path, model)
    width, height = (int(s) for s in image_size) if image_size is not None else (0, 0)
    result = ConversionResult(
        video=VideoInfo(path="", width=width, height=height, fps=0.0, frames=T),
        frames=cols["frame"].astype(np.int64), timestamps=cols["timestamp"],
        actuations=acts.astype(np.float32), modal=np.zeros((T, physics.modes.shape[1]), np.float32),
        landmarks_px=lms.astype(np.float32), pose=pose, innovation=np.zeros(T, np.float32),
        confidence=cols["confidence"].astype(np.float32), success=cols["success"].astype(bool),
        model=model, physics=physics, insertion_shift=shift,
        muscle_responses=None if shift is None else calibrated_responses(model, physics, shift))
    neutral = np.allclose(pose[0], (0, 0, 1, 0), atol=1e-6) and np.allclose(acts[0], 0, atol=1e-6)
    if neutral and image_size is not None:
        points = {nm: (float(x), float(y)) for nm, (x, y) in zip(LANDMARK_NAMES, lms[0])}
        result.landmarks = LandmarkSet(int(cols["frame"][0]), (width, height), points)
        result.placement = fit_face(model, points, (width, height), frame=int(cols["frame"][0]))
    return result
