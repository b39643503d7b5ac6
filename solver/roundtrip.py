"""Round trip (issue 5): synthesize a clip with a *perturbed* face, analyse it, compare with truth.

Not an "inverse crime": the clip is made by a different model than the one that analyses it — a
finer mesh (``FaceShape.density``), muscle insertions moved and stiffness changed by up to ±20%,
the full dynamic response (``physics.simulate``), a dense warp interpolated over the image
(Clough–Tocher, not the analyser's barycentric 𝓕) applied with ``cv2.remap``, camera noise
σ = 2 grey levels, an mp4v encode/decode round trip and a small rigid head motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Hand-placed landmarks on ``astronaut_frame()`` (skimage's astronaut ×1.5 about her face, 480×400).
#: Subject's LEFT (``_l``) is the image RIGHT.
ASTRONAUT_LANDMARKS: dict[str, tuple[float, float]] = {
    "eye_outer_l": (286.0, 172.5), "eye_inner_l": (259.0, 174.0),
    "eye_outer_r": (189.0, 171.0), "eye_inner_r": (216.0, 171.0),
    "brow_inner_l": (255.0, 159.0), "brow_outer_l": (290.0, 160.0),
    "brow_inner_r": (220.0, 157.5), "brow_outer_r": (185.0, 161.0),
    "nose_tip": (237.5, 212.5), "mouth_corner_l": (272.5, 230.0), "mouth_corner_r": (210.0, 232.5),
    "lip_upper_mid": (241.0, 229.0), "lip_lower_mid": (242.5, 249.0), "chin": (247.5, 282.5),
}
ASTRONAUT_SIZE = (480, 400)


def astronaut_frame() -> np.ndarray:
    """skimage's astronaut (grey) scaled ×1.5 about her face into a 480×400 frame (uint8)."""
    import cv2
    import skimage.data
    g = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2GRAY)
    c, s = np.array([225.0, 120.0]), 1.5
    w, h = ASTRONAUT_SIZE
    A = np.array([[s, 0, w / 2 - s * c[0]], [0, s, h / 2 - s * c[1]]])
    return cv2.warpAffine(g, A, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT101)


@dataclass(frozen=True)
class RigidPlacement:
    """ADAPTER (used only when ``solver.placement`` is unavailable): a similarity-only placement
    with the contract's projection ``translation + scale · R_img(roll) · [x, −y]``."""

    frame: int
    image_size: tuple
    scale: float
    roll_deg: float
    translation: np.ndarray
    vertices: np.ndarray
    landmarks_px: dict

    def project(self, v):
        t = np.deg2rad(self.roll_deg)
        R = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
        v = np.asarray(v, dtype=np.float64)
        return self.translation + self.scale * (np.stack([v[:, 0], -v[:, 1]], 1) @ R.T)

    def unproject_displacement(self, d_px):
        t = np.deg2rad(self.roll_deg)
        R = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
        d = np.asarray(d_px, dtype=np.float64) @ R / self.scale
        return np.stack([d[:, 0], -d[:, 1]], 1)


def rigid_placement(model, landmarks_px: dict, image_size, frame: int = 0) -> RigidPlacement:
    """ADAPTER: least-squares similarity from the model's landmark vertices to ``landmarks_px``."""
    from .actuators import LANDMARK_NAMES
    from .pose import fit_similarity
    src = np.array([[model.vertices[model.landmarks[n]][0], -model.vertices[model.landmarks[n]][1]]
                    for n in LANDMARK_NAMES])
    dst = np.array([landmarks_px[n] for n in LANDMARK_NAMES], dtype=np.float64)
    pose, _ = fit_similarity(src, dst, center=(0.0, 0.0), huber=100.0)
    return RigidPlacement(frame, tuple(image_size), pose.scale, pose.roll_deg,
                          np.array([pose.tx, pose.ty]), np.asarray(model.vertices, float).copy(),
                          dict(landmarks_px))


def place_face(model, landmarks_px: dict, image_size, frame: int = 0):
    """``solver.placement.fit_face`` when available, else the rigid adapter above."""
    try:
        from .placement import fit_face
    except ImportError:
        return rigid_placement(model, landmarks_px, image_size, frame)
    return fit_face(model, landmarks_px, image_size, frame=frame)


# ------------------------------------------------------------------------------------------------
# Truth: actuation profiles, head motion, a perturbed physical model and its dynamic response
# ------------------------------------------------------------------------------------------------
CASES: tuple[str, ...] = ("smile", "raise_brow", "surprise", "anger", "disgust", "smile_left",
                          "combination")


def case_actuations(case: str) -> np.ndarray:
    """Peak 36-vector of a round-trip case (library expressions; left-only smile; a combination)."""
    from .actuators import ACTUATORS, expression_actuations
    if case == "smile_left":
        a = expression_actuations("smile")
        return np.array([v if spec.side == "l" else 0.0 for v, spec in zip(a, ACTUATORS)])
    if case == "combination":
        return 0.6 * expression_actuations("smile") + 0.7 * expression_actuations("raise_brow")
    return expression_actuations(case)


def actuation_profile(case: str, frames: int = 40, *, onset: int = 5, rise: int = 10, hold: int = 10):
    """(T, 36): neutral, raised-cosine onset, apex, raised-cosine offset, neutral (§6.2 phases)."""
    t = np.arange(frames, dtype=np.float64)
    up = np.clip((t - onset) / rise, 0, 1)
    down = np.clip((t - onset - rise - hold) / rise, 0, 1)
    env = 0.5 - 0.5 * np.cos(np.pi * up) - (0.5 - 0.5 * np.cos(np.pi * down))
    return env[:, None] * case_actuations(case)[None, :]


def head_motion(frames: int, center, *, seed: int = 0, translation_px: float = 3.0,
                roll_deg: float = 4.0, scale: float = 0.04):
    """Smooth small rigid motion (translation, roll ≤ 5°, scale ±5%) about ``center``."""
    from .pose import Pose
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)
    ph = rng.uniform(0, 2 * np.pi, 4)
    s = np.sin(np.pi * t)                       # starts and ends at the placement pose... almost
    return [Pose(translation_px * s[i] * np.sin(2 * np.pi * t[i] + ph[0]),
                 translation_px * s[i] * np.cos(2 * np.pi * t[i] + ph[1]),
                 1.0 + scale * s[i] * np.sin(np.pi * t[i] + ph[2]),
                 roll_deg * s[i] * np.sin(2 * np.pi * t[i] + ph[3]),
                 (float(center[0]), float(center[1]))) for i in range(frames)]


def insertion_offsets(model, *, seed: int = 1, insertion_shift: float = 0.1) -> dict:
    """``{muscle id: (2,) mm}``: the in-plane moves :func:`perturb_model` gives the linear
    muscles' insertions, each up to ``insertion_shift`` of its length in a random direction (the
    truth an insertion calibration is checked against)."""
    from .muscles import muscle_length
    rng = np.random.default_rng(seed)
    out = {}
    for mu in model.muscles:
        if mu.kind == "linear":
            d = rng.normal(size=2)
            d *= rng.uniform(0.5, 1.0) * insertion_shift * muscle_length(mu) / np.linalg.norm(d)
            out[mu.id] = d
    return out


def perturb_model(model, *, seed: int = 1, insertion_shift: float = 0.1):
    """The generic face with every linear muscle's insertion moved on the skin by
    :func:`insertion_offsets` (its zone of influence moves with it,
    :func:`solver.muscles.move_insertion`); sphincter rings and the jaw keep their geometry."""
    import dataclasses
    from .muscles import move_insertion
    offsets = insertion_offsets(model, seed=seed, insertion_shift=insertion_shift)
    muscles = [move_insertion(model, mu, offsets[mu.id]) or mu if mu.id in offsets else mu
               for mu in model.muscles]
    return dataclasses.replace(model, muscles=tuple(muscles))


def perturb_material(*, seed: int = 2, stiffness: float = 0.2):
    """Skin material with its moduli changed by up to ±``stiffness`` and every region's soft-tissue
    thickness by up to ±``stiffness`` (so the stiffness varies over the face, not only globally)."""
    import dataclasses
    from .materials import DEFAULT_SKIN
    rng = np.random.default_rng(seed)
    m = DEFAULT_SKIN
    thick = np.asarray(m.region_thickness) * (1.0 + rng.uniform(-stiffness, stiffness, len(m.region_thickness)))
    return dataclasses.replace(m, E_skin=m.E_skin * (1 + rng.uniform(-stiffness, stiffness)),
                               E_sub=m.E_sub * (1 + rng.uniform(-stiffness, stiffness)),
                               region_thickness=tuple(float(t) for t in thick))


def perturbed_face(density: float = 1.4, *, seed: int = 1, insertion_shift: float = 0.1,
                   stiffness: float = 0.2):
    """(model, physics) of the generating face: a finer mesh, moved insertions, other stiffness —
    built by the physics engineer's own ``face_physics`` (lip contact and all)."""
    from .facemodel import FaceShape, generic_face
    from .physics import face_physics
    gm = perturb_model(generic_face(FaceShape(density=density)), seed=seed, insertion_shift=insertion_shift)
    return gm, face_physics(gm, material=perturb_material(seed=seed + 1, stiffness=stiffness))


def simulate_response(physics, actuations: np.ndarray, dt: float, *, n_modes: int = 60) -> np.ndarray:
    """(T, 3n) full dynamic response to piecewise-constant actuations (Eq. 4.1).

    ``solver.physics.simulate`` (exact modal ZOH + quasi-static correction); otherwise modal superposition on the
    Ritz basis [first modes, static responses] (exact statics) with zero-order hold.
    """
    try:
        from .physics import simulate
    except ImportError:
        simulate = None
    if simulate is not None:
        return np.asarray(simulate(physics, actuations, dt))
    from .estimation import continuous_system, discretize_zoh, reduced_model
    rm = reduced_model(physics, n_modes=n_modes)
    Ad, Bd = discretize_zoh(*continuous_system(rm), dt)
    x = np.zeros(2 * rm.k)
    out = np.empty((len(actuations), rm.Phi.shape[0]))
    for i, a in enumerate(actuations):
        x = Ad @ x + Bd @ a            # the frame shows the state after one interval of a
        out[i] = rm.Phi @ x[:rm.k]
    return out


# ------------------------------------------------------------------------------------------------
# Rendering the clip: dense warp, head motion, camera noise, mp4v round trip
# ------------------------------------------------------------------------------------------------
def dense_fields(placement, model, disp_mm: np.ndarray, box) -> np.ndarray:
    """(T, h, w, 2) px displacement images over ``box`` from vertex displacements (T, n, 3) mm.

    C1 Clough–Tocher interpolation over the projected vertices (not the analyser's piecewise-linear
    𝓕), smoothly faded to zero outside the face.
    """
    import cv2
    from scipy.interpolate import CloughTocher2DInterpolator
    from scipy.spatial import Delaunay
    x0, y0, x1, y1 = box
    T = len(disp_mm)
    vpx = np.asarray(placement.project(placement.vertices))
    t = np.deg2rad(placement.roll_deg)
    L = placement.scale * np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]]) @ np.diag([1.0, -1.0])
    d_px = np.einsum("ij,tnj->tni", L, disp_mm[:, :, :2])            # (T, n, 2)
    vals = d_px.transpose(1, 0, 2).reshape(len(vpx), 2 * T)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    q = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    ct = CloughTocher2DInterpolator(Delaunay(vpx), vals, fill_value=np.nan)
    out = ct(q).reshape(y1 - y0, x1 - x0, T, 2).transpose(2, 0, 1, 3)
    inside = np.isfinite(out[0, ..., 0]).astype(np.float32)
    out = np.nan_to_num(out).astype(np.float32)
    s = 0.04 * max(x1 - x0, y1 - y0)
    Wb = cv2.GaussianBlur(inside, (0, 0), s)
    fade = np.minimum(1.0, Wb * 3)
    for i in range(T):
        for c in range(2):
            Db = cv2.GaussianBlur(out[i, ..., c] * inside, (0, 0), s)
            out[i, ..., c] = np.where(inside > 0, out[i, ..., c], Db / np.maximum(Wb, 1e-6) * fade)
    return out


#: Newton steps of the clip renderer's inverse warp: :func:`warp_frame` renders with them and
#: :func:`shown_by_frame` asks the same inverse which skin a frame shows.
RENDER_NEWTON_STEPS = 8


def invert_displacement(field: np.ndarray, origin, q: np.ndarray, iterations: int = RENDER_NEWTON_STEPS,
                        max_step_px: float = 3.0, fixed_point_iterations: int = 30) -> np.ndarray:
    """``p`` with ``p + D(p) = q`` for a displacement image ``D`` (h, w, 2) whose pixel (0, 0) sits
    at ``origin``; ``q`` (…, 2) float32/64 points.

    Newton's method on the field's own Jacobian (central differences, sampled bilinearly with
    it), after fixed-point steps.  The plain fixed-point iteration ``p ← q − D(p)`` converges
    only where the field's gradient is below 1: a brow lifted 8 px over the still upper lid
    stretches the skin between them 2.6 times, and there it never converged (residuals up to
    16 px), so the frame did not show the motion it was labelled with.  Steps are capped at
    ``max_step_px`` to stay stable across the field's rim.
    """
    import cv2
    f32 = np.ascontiguousarray(field, dtype=np.float32)
    # [dDx/dx, dDy/dx, dDx/dy, dDy/dy]
    G = np.concatenate([np.gradient(f32, axis=1), np.gradient(f32, axis=0)], -1)
    ox, oy = float(origin[0]), float(origin[1])

    def at(img, p):
        return cv2.remap(img, (p[..., 0] - ox).astype(np.float32), (p[..., 1] - oy).astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    q = np.asarray(q, dtype=np.float64)

    def residual(p):
        return np.hypot(*(p + at(f32, p) - q).transpose(2, 0, 1))

    # Fixed point first (it converges wherever |∇D| < 1, and never strays), then Newton from it;
    # each pixel keeps whichever leaves the smaller residual (Newton can stray where D jumps).
    p_fixed = q.copy()
    for _ in range(fixed_point_iterations):
        p_fixed = q - at(f32, p_fixed)
    p = p_fixed.copy()
    for _ in range(iterations):
        d, g = at(f32, p), at(G, p)
        rx, ry = p[..., 0] + d[..., 0] - q[..., 0], p[..., 1] + d[..., 1] - q[..., 1]
        a, b, c, e = 1.0 + g[..., 0], g[..., 2], g[..., 1], 1.0 + g[..., 3]     # J = [[a, b], [c, e]]
        det = a * e - b * c
        det = np.where(np.abs(det) < 1e-3, np.copysign(1e-3, det), det)
        sx, sy = (e * rx - b * ry) / det, (a * ry - c * rx) / det
        n = np.hypot(sx, sy)
        k = np.minimum(1.0, max_step_px / np.maximum(n, 1e-12))
        p = p - np.stack([sx * k, sy * k], -1)
    better = residual(p) < residual(p_fixed)
    return np.where(better[..., None], p, p_fixed)


def shown_by_frame(field: np.ndarray, origin, points: np.ndarray, displacement: np.ndarray,
                   iterations: int = RENDER_NEWTON_STEPS, tol_px: float = 0.5) -> np.ndarray:
    """(n,) bool: whether a frame rendered by :func:`warp_frame` shows the skin at ``points``
    (placement px) where ``field`` moved it by ``displacement`` (n, 2) px.

    Where the generating map folds over (det(I + ∇D) < 0: skin pushed over other skin, anger's
    inner brows and nasal root), several points land on one pixel and the frame shows one of
    them; a point is shown when the renderer's own inverse at its image returns it (to
    ``tol_px``).  The skin under a fold has no image motion for any tracker to measure.
    """
    pts = np.asarray(points, np.float64)
    back = invert_displacement(field, origin, (pts + displacement)[None], iterations)[0]
    return np.hypot(*(back - pts).T) <= tol_px


def warp_frame(ref: np.ndarray, field: np.ndarray, box, pose,
               iterations: int = RENDER_NEWTON_STEPS) -> np.ndarray:
    """Frame = ref warped by the non-rigid ``field`` (placement px over ``box``) then ``pose``.

    Backward map: for each output pixel x, ``q = pose⁻¹(x)`` and ``p + D(p) = q`` solved by
    :func:`invert_displacement`, so the forward motion is ``p ↦ pose(p + D(p))``: on the round
    trip's clips to 0.007 px on average and 0.3 px at worst, except where the map folds over (the
    parting lips under a jaw drop: a few hundred pixels inside the mouth, which has no inverse).
    """
    import cv2
    h, w = ref.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    q = pose.inverse_apply(np.stack([xs, ys], -1))
    p = q.copy()      # outside the field's box D = 0, so p = q; invert only the rows/columns over it
    x0, y0, x1, y1 = box
    over = (q[..., 0] > x0 - 1) & (q[..., 0] < x1) & (q[..., 1] > y0 - 1) & (q[..., 1] < y1)
    if over.any():
        rows, cols = np.flatnonzero(over.any(1)), np.flatnonzero(over.any(0))
        r, c = slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)
        p[r, c] = invert_displacement(field, (x0, y0), q[r, c], iterations)
    return cv2.remap(ref.astype(np.float32), p[..., 0].astype(np.float32), p[..., 1].astype(np.float32),
                     cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT101)


def mp4v_roundtrip(frames: list, fps: float, path) -> list:
    """Encode with OpenCV's mp4v (MPEG-4 part 2) and decode again (grey uint8 frames)."""
    import cv2
    h, w = frames[0].shape
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h), True)
    if not wr.isOpened():
        raise RuntimeError(f"cannot open an mp4v writer for {path}")
    for f in frames:
        wr.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    wr.release()
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    cap.release()
    if len(out) != len(frames):
        raise RuntimeError(f"mp4v round trip decoded {len(out)} of {len(frames)} frames")
    return out


@dataclass
class Clip:
    frames: list                 # decoded grey uint8 frames; frames[0] is the placement frame
    actuations: np.ndarray       # (T, 36) truth
    poses: list                  # (T,) Pose truth
    landmarks_px: np.ndarray     # (T, 14, 2) truth
    field: np.ndarray            # (T, h, w, 2) truth non-rigid displacement (placement px)
    box: tuple


def make_clip(case: str, ref: np.ndarray, gen_model, gen_placement, gen_physics, fps: float, *,
              frames: int = 40, noise: float = 2.0, codec: bool = True, head: bool = True,
              seed: int = 0, workdir=None, actuations: np.ndarray | None = None) -> Clip:
    """Synthesize one round-trip clip with the generating (possibly perturbed) model.

    ``actuations`` (T, 36) replaces the case's profile (``frames`` is then T), e.g. for the demo clip.
    """
    import tempfile
    from pathlib import Path
    from .actuators import LANDMARK_NAMES
    from .pose import Pose
    rng = np.random.default_rng(seed)
    if actuations is None:
        acts = actuation_profile(case, frames)
    else:
        acts = np.asarray(actuations, dtype=np.float64)
        frames = len(acts)
    u = simulate_response(gen_physics, acts, 1.0 / fps)
    n = len(gen_placement.vertices)
    disp = u.reshape(frames, n, 3)
    vpx = np.asarray(gen_placement.project(gen_placement.vertices))
    fixed = np.asarray(gen_model.fixed, bool)
    center = vpx[fixed].mean(0)
    poses = head_motion(frames, center, seed=seed) if head else [Pose(center=tuple(center))] * frames
    poses[0] = Pose(center=(float(center[0]), float(center[1])))
    lo = np.floor(vpx.min(0) - 0.3 * np.ptp(vpx, 0)).astype(int)
    hi = np.ceil(vpx.max(0) + 0.3 * np.ptp(vpx, 0)).astype(int)
    h, w = ref.shape
    box = (max(lo[0], 0), max(lo[1], 0), min(hi[0], w), min(hi[1], h))
    field = dense_fields(gen_placement, gen_model, disp, box)
    t = np.deg2rad(gen_placement.roll_deg)
    L = gen_placement.scale * np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]]) @ np.diag([1.0, -1.0])
    lm = np.array([gen_model.landmarks[nm] for nm in LANDMARK_NAMES])
    lm_px = np.stack([poses[i].apply(vpx[lm] + disp[i, lm, :2] @ L.T) for i in range(frames)])
    out = []
    for i in range(frames):
        img = ref.astype(np.float32) if i == 0 else warp_frame(ref, field[i], box, poses[i])
        img = img + rng.normal(0.0, noise, img.shape)
        out.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    if codec:
        with tempfile.TemporaryDirectory(dir=workdir) as tmp:
            out = mp4v_roundtrip(out, fps, Path(tmp) / f"{case}.mp4")
    return Clip(out, acts, poses, lm_px, field, box)


# ------------------------------------------------------------------------------------------------
# Analysis and scores
# ------------------------------------------------------------------------------------------------
def analyse(clip: Clip, model, physics, placement, fps: float, *, max_face_px=None, flow_function=None,
            **tracker_options):
    """Run :class:`~solver.estimation.FaceTracker` over a clip; returns per-frame arrays.

    ``max_face_px`` analyses at :class:`~solver.estimation.WorkingScale` as the pipeline does; the
    tracker returned for :func:`scores` is then one in the clip's pixels (not stepped).
    """
    from .estimation import FaceTracker, WorkingScale
    ws = WorkingScale(placement, max_face_px)
    tr = FaceTracker(model, physics, ws.placement, ws.frame(clip.frames[0]), fps,
                     flow_function=flow_function, **tracker_options)
    res = [ws.result(tr.neutral_result())]
    qs = [np.zeros(tr.rm.k)]
    # The flow's own vertex measurement (last pass, placement px of the clip): what the estimate
    # was given, so scores() can separate measurement error from the model's (NaN: not measured).
    measured_idx = tr.meas_idx
    measured = [np.zeros((len(measured_idx), 2))]
    info = [np.full(len(measured_idx), np.nan)]
    for f in clip.frames[1:]:
        res.append(ws.result(tr.step(ws.frame(f))))
        qs.append(tr.est.x[:tr.rm.k].copy())     # the Kalman estimate in the reduced basis
        m_ = tr.last_measurement
        measured.append(np.full((len(measured_idx), 2), np.nan) if m_ is None else m_ / ws.s)
        info.append(np.full(len(measured_idx), np.nan) if m_ is None else tr.last_measurement_info)
    landmarks = np.array([r.landmarks_px for r in res])
    if tr.insertion_shift is not None:     # the landmarks of the final shape keys, as the pipeline's
        landmarks = tr.recalibrated_landmarks(landmarks, [r.actuations for r in res], [r.pose for r in res],
                                              [r.insertion_shift for r in res], scale=1.0 / ws.s)
    if ws.s != 1.0:
        clipped = tr.est.clip_count
        stepped = tr
        tr = FaceTracker(model, physics, placement, clip.frames[0], fps, **tracker_options)
        tr.est.clip_count = clipped
        if stepped.insertion_shift is not None:      # (scores() reads the calibrated U a)
            tr._set_shift(stepped._shift)
    return tr, {
        "q": np.array(qs),
        "measured": np.array(measured),
        "measured_idx": np.asarray(measured_idx),
        "measured_info": np.array(info),
        "actuations": np.array([r.actuations for r in res]),
        "landmarks_px": landmarks,
        "pose": np.array([r.pose for r in res]),
        "displacements": np.array([r.displacements for r in res]),
        "success": np.array([r.success for r in res]),
        "confidence": np.array([r.confidence for r in res]),
        # (T, 36, 2) the insertion shifts each frame was reported with (calibrate_insertions)
        "insertion_shift": None if res[0].insertion_shift is None else np.array([r.insertion_shift for r in res]),
    }


def scores(clip: Clip, out: dict, tracker) -> dict:
    """Issue 5's goals for one clip."""
    import cv2
    from .actuators import GROUP_NAMES, group_matrix, ACTUATORS
    T = len(clip.frames)
    # Landmarks (frame px, rigid + non-rigid) against truth; motion RMS for the relative goal.
    lm_err = out["landmarks_px"] - clip.landmarks_px
    lm_rms = float(np.sqrt((lm_err ** 2).sum(-1).mean()))
    # The same landmarks from the Kalman estimate itself (Ψ q̂ instead of the shape keys' U a):
    # separates what the 36 static responses cannot represent from what was not measured.
    from .pose import Pose
    lm_idx = tracker.lm_idx
    modal_v = np.stack([tracker._disp_px(q) for q in out["q"]])      # Ψ q̂, (T, n, 2) placement px
    lm_q = [Pose(*out["pose"][i], center=tracker.pose0.center).apply(
        tracker.mapping.vertex_px[lm_idx] + modal_v[i, lm_idx]) for i in range(T)]
    lm_modal_rms = float(np.sqrt(((np.array(lm_q) - clip.landmarks_px) ** 2).sum(-1).mean()))
    # ... and from the reported (observed) displacements: the landmarks are the shape keys' U a,
    # as the .blend shows them; the displacements add the measured motion the muscles do not
    # explain (``TrackerOptions.residual_motion``).
    est_v = out["displacements"][:, :, :2] @ tracker.L.T
    lm_obs = [Pose(*out["pose"][i], center=tracker.pose0.center).apply(
        tracker.mapping.vertex_px[lm_idx] + est_v[i, lm_idx]) for i in range(T)]
    lm_observed_rms = float(np.sqrt(((np.array(lm_obs) - clip.landmarks_px) ** 2).sum(-1).mean()))
    lm_motion = clip.landmarks_px - clip.landmarks_px[0]
    lm_motion_rms = float(np.sqrt((lm_motion ** 2).sum(-1).mean()))
    # Vertex non-rigid 2-D motion at the analysis mesh's vertices (placement px).
    m = tracker.mapping
    vpx = m.vertex_px
    x0, y0 = clip.box[0], clip.box[1]
    truth_v = np.stack([cv2.remap(clip.field[i], (vpx[:, 0] - x0).astype(np.float32)[None],
                                  (vpx[:, 1] - y0).astype(np.float32)[None], cv2.INTER_LINEAR)[0]
                        for i in range(T)])
    ua = (out["actuations"] @ np.asarray(tracker.muscle_responses).T).reshape(T, -1, 3)[:, :, :2] @ tracker.L.T
    # Interior vertices: seen by the camera, not on the mesh rim or the mouth seam, where the 2-D
    # image motion itself is ill-defined (silhouette, lips parting).
    seen = m.support > 1.0
    model = tracker.model
    edge = np.concatenate([np.asarray(model.rim), np.asarray(model.upper_lip_seam),
                           np.asarray(model.lower_lip_seam)]).astype(np.int64)
    seen[edge] = False
    v_err = float(np.sqrt(((est_v - truth_v)[:, seen] ** 2).sum(-1).mean()))
    # The same over the skin the frames show: not under a fold of the generating map, where
    # the frame shows other skin (``shown_by_frame``; the goal above still counts it).
    shown = np.stack([shown_by_frame(clip.field[i], (x0, y0), vpx[seen], truth_v[i, seen])
                      for i in range(T)])
    v_shown = float(np.sqrt(((est_v - truth_v)[:, seen][shown] ** 2).sum(-1).mean()))
    v_hidden = float(1.0 - shown.mean())
    # The same vertices from the Kalman estimate itself (Ψ q̂), as for the landmarks above.
    v_modal = float(np.sqrt(((modal_v - truth_v)[:, seen] ** 2).sum(-1).mean()))
    v_muscles = float(np.sqrt(((ua - truth_v)[:, seen] ** 2).sum(-1).mean()))
    v_motion = float(np.sqrt((truth_v[:, seen] ** 2).sum(-1).mean()))
    # What limits v_err: (1) the measurement itself — the flow's last-pass vertex motion, mapped
    # by 𝓜, at the same vertices; (2) the span — the best per-frame least-squares fit of the 36
    # shape keys' visible motion to the true motion, the floor of any estimate U a: with any a,
    # and with a in the feed-forward's bounds (``EstimatorOptions.feedforward_bounds``).
    v_meas = v_low_info_share = float("nan")
    if "measured" in out:
        mi = np.asarray(out["measured_idx"])
        sel = seen[mi]
        e_meas = (out["measured"][:, sel] - truth_v[:, mi[sel]])
        ok = np.isfinite(e_meas).all((1, 2))
        if ok.any():
            v_meas = float(np.sqrt((e_meas[ok] ** 2).sum(-1).mean()))
            # Where the error is: its share on the quarter of these vertices about which the
            # flow's own covariance says it measured least (mean information over the clip).
            info_v = np.nanmean(out["measured_info"][ok][:, sel], 0)
            e_out = ((est_v - truth_v)[:, mi[sel]] ** 2).sum(-1).sum(0)
            low = info_v <= np.quantile(info_v, 0.25)
            v_low_info_share = float(e_out[low].sum() / max(e_out.sum(), 1e-300))
    U_keys = np.asarray(tracker.muscle_responses)          # the shape keys (calibrated, if so)
    Uv = np.einsum("ij,njk->nik", tracker.L, U_keys.reshape(-1, 3, U_keys.shape[1])[:, :2])[seen]
    Uv = Uv.reshape(-1, Uv.shape[-1])
    tv = truth_v[:, seen].reshape(T, -1).T
    span_res = Uv @ np.linalg.lstsq(Uv, tv, rcond=None)[0] - tv
    v_span = float(np.sqrt((span_res ** 2).sum(0).sum() / (T * seen.sum())))
    from .estimation import box_least_squares
    lo, hi = tracker.est.o.feedforward_bounds or (-np.inf, np.inf)
    NU = Uv.T @ Uv
    NU += 1e-9 * np.trace(NU) / len(NU) * np.eye(len(NU))
    a_b = np.array([box_least_squares(NU, Uv.T @ tv[:, i], lo, hi) for i in range(T)]).T
    v_span_bounded = float(np.sqrt(((Uv @ a_b - tv) ** 2).sum() / (T * seen.sum())))
    # Pose.
    # Truth poses are about the generating mesh's fixed-node centroid; re-express them about the
    # analyser's (DESIGN.md's centre): t' = t + (I − A)(c − c_gen).
    c = np.asarray(tracker.pose0.center)
    tp = []
    for p in clip.poses:
        t = np.array([p.tx, p.ty]) + (np.eye(2) - p.matrix) @ (c - np.asarray(p.center))
        tp.append((t[0], t[1], p.scale, p.roll_deg))
    tp = np.array(tp)
    ep = out["pose"]
    pose_t = float(np.sqrt(((ep[:, :2] - tp[:, :2]) ** 2).sum(1).mean()))
    pose_s = float(np.abs(ep[:, 2] / tp[:, 2] - 1).max() * 100)
    pose_r = float(np.abs(ep[:, 3] - tp[:, 3]).max())
    # Groups.
    G = group_matrix()
    gt, ge = clip.actuations @ G.T, out["actuations"] @ G.T
    peaks = np.abs(gt).max(0)
    active = peaks > 0.02
    top = peaks.max()
    r = {}
    leak = {}
    for g in range(G.shape[0]):
        if active[g]:
            r[g + 1] = float(np.corrcoef(gt[:, g], ge[:, g])[0, 1]) if np.std(ge[:, g]) > 0 else 0.0
        else:
            leak[g + 1] = float(np.abs(ge[:, g]).max() / top)
    # The identifiability limit: the best bounded static fit of the analyser's 36 shape keys to the
    # *true* image motion at the apex (no flow, no noise) — its inactive-group peak is what no
    # estimator using this muscle set could beat.
    apex = int(np.argmax(np.abs(clip.actuations).sum(1)))
    a_fit = a_b[:, apex]               # (the bounded per-frame fit above, at the apex)
    g_fit = G @ a_fit
    g_apex = np.abs(gt[apex]).max()
    fit_leak = float(max([abs(g_fit[g]) for g in range(G.shape[0]) if not active[g]] or [0.0]) / max(g_apex, 1e-9))
    res = dict(lm_rms=lm_rms, lm_modal_rms=lm_modal_rms, lm_observed_rms=lm_observed_rms,
               lm_motion_rms=lm_motion_rms, fit_leak=fit_leak,
               v_rms=v_err, v_modal_rms=v_modal, v_muscles_rms=v_muscles, v_motion_rms=v_motion,
               v_measured_rms=v_meas, v_span_rms=v_span, v_shown_rms=v_shown, v_hidden=v_hidden,
               v_span_bounded_rms=v_span_bounded, v_low_info_share=v_low_info_share,
               pose_t=pose_t, pose_r=pose_r, pose_s=pose_s, r=r, leak=leak,
               frames_failed=int((~out["success"]).sum()), clipped=int(tracker.clipped_count))
    left = [j for j, a in enumerate(ACTUATORS) if a.side == "l"]
    right = [j for j, a in enumerate(ACTUATORS) if a.side == "r"]
    res["lr_ratio"] = float(np.abs(out["actuations"][:, right]).max() /
                            max(np.abs(out["actuations"][:, left]).max(), 1e-9))
    res["lm_goal"] = max(0.25, 0.1 * lm_motion_rms)
    res["v_goal"] = max(0.25, 0.1 * v_motion)
    return res
