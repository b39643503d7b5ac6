"""FaceTracker on real frames (solver/estimation.py): pose, static/noise stability, lost and found."""
import numpy as np
import pytest

from solver.actuators import LANDMARK_NAMES
from solver.estimation import EstimationError, FaceTracker, FrameResult
from solver.facemodel import generic_face
from solver.physics import face_physics
from solver.placement import fit_face
from solver.pose import Pose
from solver.roundtrip import astronaut_frame, warp_frame

# The hand-placed fixture on astronaut_frame() (subject's LEFT = image RIGHT) lives beside the
# frame it belongs to.
from solver.roundtrip import ASTRONAUT_LANDMARKS as LANDMARKS  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    model = generic_face()
    physics = face_physics(model)
    ref = astronaut_frame()
    placement = fit_face(model, LANDMARKS, (ref.shape[1], ref.shape[0]))
    return model, physics, placement, ref


def _noisy(img, rng, sigma=2.0):
    return np.clip(np.round(img.astype(np.float32) + rng.normal(0, sigma, img.shape)), 0, 255).astype(np.uint8)


def _rigid(ref, pose):
    return np.clip(warp_frame(ref, np.zeros((4, 4, 2), np.float32), (0, 0, 4, 4), pose), 0, 255)


def test_contract_shapes_and_neutral_frame(scene):
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0)
    r0 = tr.neutral_result()
    assert isinstance(r0, FrameResult) and r0.pose == (0.0, 0.0, 1.0, 0.0)
    lm0 = placement.project(placement.vertices[[model.landmarks[n] for n in LANDMARK_NAMES]])
    assert np.allclose(r0.landmarks_px, lm0)
    r = tr.step(ref)
    assert r.actuations.shape == (36,) and r.modal.shape == (physics.modes.shape[1],)
    assert r.displacements.shape == (len(model.vertices), 3) and r.landmarks_px.shape == (14, 2)
    # What Blender shows: landmarks = pose ∘ project(fitted + U a); the displacements are U a plus
    # the observed residual, in x and y of the measured vertices and the pose's fixed nodes only.
    Ua = (physics.U @ r.actuations).reshape(-1, 3)
    pose = Pose(*r.pose, center=tr.pose0.center)
    lm = pose.apply(placement.project((placement.vertices + Ua)[[model.landmarks[n] for n in LANDMARK_NAMES]]))
    assert np.allclose(lm, r.landmarks_px, atol=1e-6)
    extra = r.displacements - Ua
    assert np.allclose(extra[:, 2], 0.0)
    assert np.array_equal(tr.residual_idx, np.concatenate([tr.meas_idx, tr.fixed_idx]))
    unmeasured = np.setdiff1d(np.arange(len(Ua)), tr.residual_idx)
    assert np.allclose(extra[unmeasured], 0.0)
    assert np.allclose(extra[tr.residual_idx, :2], tr.residual_mm)
    assert np.array_equal(FaceTracker(model, physics, placement, ref, 30.0,
                                      residual_on_fixed=False).residual_idx, tr.meas_idx)
    with pytest.raises(EstimationError):
        tr.step(ref[:-2])
    with pytest.raises(EstimationError):
        FaceTracker(model, physics, placement, ref, 0.0)


@pytest.mark.parametrize("variance", ["region", "frame"])
def test_residual_motion_is_the_posterior_mean_of_the_muscles_response_and_the_measurement(scene, variance):
    """§5.3's fine level: U a as a prior of variance σu² (the residual's mean square in the region
    windows, spread as the coarse level spreads region motions, or over the frame) and the
    measurement with its covariance Λm give U a + σu² (σu² I + Λm)⁻¹ (y − U a)."""
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0, residual_variance=variance)
    rng = np.random.default_rng(7)
    v = len(tr.meas_idx)
    a = np.zeros(36)
    a[3] = 0.4
    Ua_px = (physics.U @ a).reshape(-1, 3)[tr.meas_idx, :2] @ tr.L.T
    # One side of the face far from what the muscles explain, the other close to it.
    far = tr.mapping.vertex_px[tr.meas_idx, 0] > np.median(tr.mapping.vertex_px[tr.meas_idx, 0])
    r = rng.normal(0.0, 0.3, (v, 2)) * np.where(far, 1.0, 0.2)[:, None]
    # A random positive-definite information per vertex; vertex 0 measured almost perfectly,
    # vertex 1 hardly at all, vertex 2 an outlier the robust correction down-weighted to nothing.
    A = rng.normal(size=(v, 2, 2))
    info = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(2)
    info[0], info[1] = 1e8 * np.eye(2), 1e-8 * np.eye(2)
    robust = np.ones(v)
    robust[2] = 0.0
    tr.last_measurement = Ua_px + r
    tr._last_info_px = (info[:, 0, 0], info[:, 0, 1], info[:, 1, 1])
    tr._last_robust = robust
    # The fixed nodes: no muscle response there, so the prior is the pose alone (0); node 0
    # measured almost perfectly, node 1 slid 5 px (past the Huber knee: down-weighted, not dropped).
    f = len(tr.fixed_idx)
    rf = rng.normal(0.0, 0.3, (f, 2))
    rf[1] = (0.0, 5.0)
    Bf = rng.normal(size=(f, 2, 2))
    info_f = Bf @ Bf.transpose(0, 2, 1) + 0.5 * np.eye(2)
    info_f[0] = 1e8 * np.eye(2)
    tr._last_fixed = (rf, (info_f[:, 0, 0], info_f[:, 0, 1], info_f[:, 1, 1]))
    got = tr.residual_motion(a)
    assert got.shape == (v + f, 2)
    w = np.maximum(robust, 1e-6)
    if variance == "region":
        region = np.asarray(model.vertex_region)[tr.meas_idx]
        spread = tr.mapping.coarse_weights[tr.meas_idx]
        sums = np.bincount(region, w * (r ** 2).sum(1), minlength=spread.shape[1])
        weights = np.bincount(region, w, minlength=spread.shape[1])
        su2 = (spread @ sums) / (2 * (spread @ weights))
        assert su2[far].mean() > 5 * su2[~far].mean()    # a local variance, not one number
        spread_f = tr.mapping.coarse_weights[tr.fixed_idx]
        su2_f = (spread_f @ sums) / (2 * (spread_f @ weights))
    else:
        su2 = np.full(v, (w * (r ** 2).sum(1)).sum() / (2 * w.sum()))
        su2_f = np.full(f, su2[0])
    Lm = np.linalg.inv(info) / w[:, None, None]
    want = np.einsum("v,vij,vj->vi", su2, np.linalg.inv(su2[:, None, None] * np.eye(2) + Lm), r)
    assert np.allclose(got[:v], want, rtol=1e-6, atol=1e-9)
    assert np.allclose(got[0], r[0], atol=1e-6)          # a perfect measurement is taken whole
    assert np.abs(got[1:3]).max() < 1e-6                 # an unmeasured or rejected one not at all
    wf = np.minimum(1.0, tr.o.huber_px / np.hypot(*rf.T))
    assert wf[1] == pytest.approx(0.2)
    Lf = np.linalg.inv(info_f) / wf[:, None, None]
    want_f = np.einsum("v,vij,vj->vi", su2_f, np.linalg.inv(su2_f[:, None, None] * np.eye(2) + Lf), rf)
    assert np.allclose(got[v:], want_f, rtol=1e-6, atol=1e-9)
    assert np.allclose(got[v], rf[0], atol=1e-6)
    assert 0.0 < got[v + 1, 1] < 5.0
    # Where the muscles explain the measurement exactly and the fixed nodes did not move, nothing
    # is added.
    tr.last_measurement = Ua_px.copy()
    tr._last_fixed = (np.zeros((f, 2)), tr._last_fixed[1])
    assert np.abs(tr.residual_motion(a)).max() < 1e-12
    with pytest.raises(EstimationError, match="residual_variance"):
        FaceTracker(model, physics, placement, ref, 30.0, residual_variance="vertex")


def test_synthesis_warp_takes_newton_steps_where_the_skin_stretches(scene):
    """p + D(p) = q: where D stretches the skin 3× the fixed point p ← q − D(p) cannot converge
    and Newton's steps must; where D compresses (and might fold) the fixed point is kept."""
    import cv2

    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0)
    x0, y0, x1, y1 = tr.canvas_box
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    h = y1 - y0
    band_stretch, band_squeeze = y0 + 0.3 * h, y0 + 0.7 * h
    # Upward lift rising by 12 px over a few pixels (slope 2: stretch 3) and a squeeze (slope −0.6).
    Dy = 12.0 / (1.0 + np.exp(-(yy - band_stretch) / 1.5)) - 6.0 * np.tanh((yy - band_squeeze) / 10.0)
    D = np.stack([np.zeros_like(Dy), Dy.astype(np.float32)], -1)
    qy, qx = np.mgrid[y0 + 10:y1 - 10:2, x0 + 10:x1 - 10:2].astype(np.float32)
    px, py = qx.copy(), qy.copy()
    for _ in range(tr.o.warp_iterations):
        d = cv2.remap(D, px - np.float32(x0), py - np.float32(y0), cv2.INTER_LINEAR)
        px, py = qx - d[..., 0], qy - d[..., 1]

    def residual(ax, ay):
        d = cv2.remap(D, ax - np.float32(x0), ay - np.float32(y0), cv2.INTER_LINEAR)
        return np.hypot(ax + d[..., 0] - qx, ay + d[..., 1] - qy)

    nx, ny = tr._newton_inverse(D, qx, qy, px, py)
    gy = np.gradient(Dy, axis=0)
    stretch_at = cv2.remap((1.0 + gy).astype(np.float32), px - np.float32(x0), py - np.float32(y0),
                           cv2.INTER_LINEAR)
    stretched = stretch_at > 2.0
    squeezed = stretch_at < 1.0
    assert stretched.sum() > 50 and squeezed.sum() > 50
    assert np.median(residual(px, py)[stretched]) > 0.5             # the fixed point fails there
    assert np.percentile(residual(nx, ny)[stretched], 95) < 0.05    # Newton's steps do not
    assert np.array_equal(nx[squeezed], px[squeezed]) and np.array_equal(ny[squeezed], py[squeezed])
    # Ripples stretching the skin by up to 1.5× all over, on a fine grid: more selected nodes than
    # one row of cv2.remap's maps may hold (32767).
    Dy = 1.5 * np.sin(2 * np.pi * yy / 20.0)
    D = np.stack([np.zeros_like(Dy), Dy], -1).astype(np.float32)
    qy, qx = np.mgrid[y0 + 10:y1 - 10:0.75, x0 + 10:x1 - 10:0.75].astype(np.float32)
    px, py = qx.copy(), qy.copy()
    d = cv2.remap(D, px - np.float32(x0), py - np.float32(y0), cv2.INTER_LINEAR)
    px, py = qx - d[..., 0], qy - d[..., 1]                      # one fixed-point step
    stretch_at = 1.0 + cv2.remap(np.gradient(Dy, axis=0).astype(np.float32), px - np.float32(x0),
                                 py - np.float32(y0), cv2.INTER_LINEAR)
    selected = stretch_at > tr.o.warp_newton_stretch + 0.05
    nx, ny = tr._newton_inverse(D, qx, qy, px, py)
    assert selected.sum() > 32767
    assert np.percentile(residual(nx, ny)[selected], 95) < 0.05 < np.median(residual(px, py)[selected])


def test_recovers_a_synthetic_head_similarity(scene):
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0)
    rng = np.random.default_rng(1)
    c = tr.pose0.center
    for i, truth in enumerate([(1.0, -0.5, 1.01, 1.0), (2.5, -1.5, 1.03, 2.5), (3.0, -2.0, 1.04, 3.5),
                               (3.0, -2.0, 1.04, 3.5)]):
        pose = Pose(*truth, center=c)
        r = tr.step(_noisy(_rigid(ref, pose), rng))
    tx, ty, s, roll = r.pose
    assert abs(tx - 3.0) < 0.3 and abs(ty + 2.0) < 0.3
    assert abs(s / 1.04 - 1) < 0.003 and abs(roll - 3.5) < 0.3
    assert np.abs(r.actuations).max() < 0.1           # rigid motion is not explained by muscles


def test_a_duplicated_placement_frame_does_not_lose_the_face(scene):
    """A frame identical to the placement frame (a duplicated frame, a still start, a noise-free
    render) measures the face perfectly; the confidence's reference must not be set by it, or
    every ordinary frame after it would look like a lost face."""
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0)
    rng = np.random.default_rng(4)
    c = tr.pose0.center
    results = [tr.step(ref.copy()), tr.step(ref.copy())]
    for truth in [(1.0, -0.5, 1.01, 1.0), (2.0, -1.0, 1.02, 2.0), (2.0, -1.0, 1.02, 2.0)]:
        results.append(tr.step(_noisy(_rigid(ref, Pose(*truth, center=c)), rng)))
    # (Before the fix these ordinary noisy frames scored 0.66-0.81: a third of the face's
    # information "missing" against the perfect match; an expression then fell below 0.45.)
    assert all(r.confidence >= 0.9 for r in results), [round(r.confidence, 2) for r in results]
    tx, ty, s, roll = results[-1].pose
    assert abs(tx - 2.0) < 0.3 and abs(ty + 1.0) < 0.3 and abs(roll - 2.0) < 0.3


def _shake(tr, ref, rng, frames, peak_px_per_frame, period=20):
    """A head shake from rest, x(t) = A (1 − cos 2πt/P): returns (results, true poses)."""
    A = peak_px_per_frame * period / (2 * np.pi)
    c = tr.pose0.center
    out, truth = [], []
    for t in range(1, frames + 1):
        p = Pose(float(A * (1 - np.cos(2 * np.pi * t / period))),
                 float(0.3 * A * np.sin(2 * np.pi * t / period)), 1.0, 0.0, center=c)
        out.append(tr.step(_noisy(_rigid(ref, p), rng)))
        truth.append(p)
    return out, truth


def test_a_fast_head_shake_is_followed_by_predicting_the_pose(scene):
    """20 px a frame at the shake's peak (the face is 150 px wide): beyond what the flow's pyramid
    spans from the last pose, so the first pass starts from the pose advanced by its last change
    (before: 21 of 40 frames of such a shake were lost)."""
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0, iterations=1, search_on_failure=False)
    results, truth = _shake(tr, ref, np.random.default_rng(5), 30, 20.0)
    assert all(r.success for r in results), [round(r.confidence, 2) for r in results]
    err = max(np.hypot(r.pose[0] - p.tx, r.pose[1] - p.ty) for r, p in zip(results, truth))
    assert err < 0.3, err
    # Without the prediction the same shake is lost (the test would not see a regression else).
    tr = FaceTracker(model, physics, placement, ref, 30.0, iterations=1, search_on_failure=False,
                     pose_prediction=False)
    results, _ = _shake(tr, ref, np.random.default_rng(5), 30, 20.0)
    assert sum(not r.success for r in results) >= 5


def test_a_jump_is_found_again_in_the_same_frame(scene):
    """A 40 px jump (a cut back to the face, a jolt of the camera): the failed frame searches by
    correlation at once and measures again from where the face is, instead of holding."""
    model, physics, placement, ref = scene
    rng = np.random.default_rng(6)
    for search in (True, False):
        tr = FaceTracker(model, physics, placement, ref, 30.0, iterations=1, search_on_failure=search)
        r1 = tr.step(_noisy(ref, rng))
        r2 = tr.step(_noisy(_rigid(ref, Pose(40.0, 12.0, 1.0, 0.0, center=tr.pose0.center)), rng))
        assert r1.success
        if search:
            assert r2.success, r2.confidence
            assert abs(r2.pose[0] - 40.0) < 0.3 and abs(r2.pose[1] - 12.0) < 0.3
        else:
            assert not r2.success            # (the jump is beyond the flow: the search is what finds it)


def _preset(name):
    """FaceTracker options of a quality preset (``None``: FaceTracker's own defaults): the
    robustness tests also run with what ``convert`` and Analyze use by default."""
    if name is None:
        return {}
    from solver.pipeline import quality_preset
    options = quality_preset(name)[1]
    options.pop("max_face_px")          # (the astronaut's 190 px face is analysed at full size)
    return options


@pytest.mark.slow
@pytest.mark.parametrize("preset", [None, "fast"])
@pytest.mark.parametrize("kind", ["static", "noise"])
def test_static_and_pure_noise_videos_stay_near_zero(scene, kind, preset):
    model, physics, placement, ref = scene
    rng = np.random.default_rng(2)
    first = ref if kind == "static" else rng.integers(0, 256, ref.shape, dtype=np.uint8)
    # One analysis-by-synthesis pass per frame: this test is about stability, not accuracy.
    tr = FaceTracker(model, physics, placement, first, 30.0, **{**_preset(preset), "iterations": 1})
    peak = 0.0
    mean = np.zeros(36)
    for i in range(1000):
        frame = _noisy(ref, rng) if kind == "static" else rng.integers(0, 256, ref.shape, dtype=np.uint8)
        r = tr.step(frame)
        assert np.all(np.isfinite(r.actuations)) and np.all(np.isfinite(r.landmarks_px))
        peak = max(peak, float(np.abs(r.actuations).max()))
        mean += r.actuations / 1000
    assert peak < 0.15, f"{kind}: peak actuation {peak:.3f}"
    assert np.abs(mean).max() < 0.05


@pytest.mark.parametrize("preset", [None, "fast"])
def test_face_covered_for_30_frames_resumes(scene, preset):
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0, **_preset(preset))
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = tr.mapping.padded_box(0.1)
    cover = rng.integers(60, 200, (y1 - y0, x1 - x0)).astype(np.uint8)
    cover = (np.kron(cover[::12, ::12], np.ones((12, 12)))[: y1 - y0, : x1 - x0]).astype(np.uint8)
    c = tr.pose0.center
    moved = Pose(6.0, 4.0, 1.0, 0.0, center=c)          # the face comes back somewhere else
    lm_true = moved.apply(tr.neutral_result().landmarks_px)
    results = []
    for i in range(45):
        if i < 5:
            f = _noisy(ref, rng)
        elif i < 35:
            f = _noisy(ref, rng)
            f[y0:y1, x0:x1] = cover                      # a hand in front of the face
        else:
            f = _noisy(_rigid(ref, moved), rng)
        results.append(tr.step(f))
    covered = results[5:35]
    assert sum(not r.success for r in covered) >= 28   # the cover is detected, the estimate holds
    assert max(np.abs(r.actuations).max() for r in covered) < 0.3
    back = results[35:]
    first_ok = next(i for i, r in enumerate(back) if r.success)
    assert first_ok < 5
    for r in back[first_ok:first_ok + 5]:
        err = np.sqrt(((r.landmarks_px - lm_true) ** 2).sum(1)).max()
        assert err <= 2.0, f"landmark error {err:.2f} px after re-acquisition"


def test_given_frame_to_frame_flow_is_integrated(scene):
    """``step(gray, flow, cov)`` uses a prev→current flow instead of its own synthesis pass."""
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0)
    h, w = ref.shape
    cov = np.tile(np.float32([0.02, 0.0, 0.02]), (h, w, 1))
    still = np.zeros((h, w, 2), np.float32)
    for _ in range(3):
        r = tr.step(ref, still, cov)
    assert r.success and np.abs(r.actuations).max() < 0.02
    # A uniform 2-px shift of the whole image is rigid motion: it goes to the pose, not the muscles.
    shift = np.zeros((h, w, 2), np.float32)
    shift[..., 0] = 2.0
    r = tr.step(ref, shift, cov)
    assert abs(r.pose[0] - 2.0) < 0.05 and abs(r.pose[1]) < 0.05
    assert np.abs(r.actuations).max() < 0.05
    with pytest.raises(EstimationError):
        tr.step(ref, still[:, :-1], cov)


def test_a_given_flow_function_replaces_the_probabilistic_flow(scene):
    """``flow_function`` (the diagnostics' hook, e.g. a reference flow) is what the tracker measures with."""
    model, physics, placement, ref = scene
    boxes = []

    def uniform_shift(prev, nxt, levels, *, roi=None, **options):
        boxes.append(roi)
        h, w = prev.shape
        flow = np.zeros((h, w, 2), np.float32)
        flow[..., 0] = 2.0
        return flow, np.tile(np.float32([0.02, 0.0, 0.02]), (h, w, 1))

    tr = FaceTracker(model, physics, placement, ref, 30.0, flow_function=uniform_shift)
    r = tr.step(ref)        # the frame has not moved, but the given flow says it moved 2 px right
    assert boxes and all(b is not None for b in boxes)
    # Each pass measures the residual from its own synthesis, so every call adds its 2 px.
    assert r.success and abs(r.pose[0] - 2.0 * len(boxes)) < 0.1 and abs(r.pose[1]) < 0.1
    assert np.abs(r.actuations).max() < 0.05


def test_coarse_warp_grid_synthesises_the_same_frame(scene):
    model, physics, placement, ref = scene
    fine = FaceTracker(model, physics, placement, ref, 30.0, warp_step=1)
    coarse = FaceTracker(model, physics, placement, ref, 30.0, warp_step=2)
    a = np.zeros(36)
    a[[0, 1, 20, 21]] = 0.8
    disp = (fine.U_xy @ a).reshape(-1, 2) @ fine.L.T
    pose = Pose(1.3, -0.7, 1.02, 2.0, center=fine.pose0.center)
    d = np.abs(fine.synthesize(disp, pose) - coarse.synthesize(disp, pose))
    assert d.mean() < 2e-3 and np.percentile(d, 99) < 0.03      # grey levels in [0, 1]
    assert np.array_equal(fine.synthesize(0 * disp, fine.pose0), coarse.synthesize(0 * disp, coarse.pose0))


def test_working_scale_reports_in_video_pixels(scene):
    import cv2
    from solver.estimation import WorkingScale
    model, physics, _, ref = scene
    big = cv2.resize(ref, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)   # p → 2p + 0.5
    lm2 = {k: (2 * x + 0.5, 2 * y + 0.5) for k, (x, y) in LANDMARKS.items()}
    placement = fit_face(model, lm2, (big.shape[1], big.shape[0]))
    ws = WorkingScale(placement, 200)
    assert 0.4 < ws.s < 0.7
    assert WorkingScale(placement, None).s == 1.0 and WorkingScale(placement, 10_000).s == 1.0
    tr = FaceTracker(model, physics, ws.placement, ws.frame(big), 30.0)
    r0 = ws.result(tr.neutral_result())
    lm0 = placement.project(placement.vertices[[model.landmarks[n] for n in LANDMARK_NAMES]])
    assert np.allclose(r0.landmarks_px, lm0, atol=1e-6)
    # A head similarity in the video's pixels is reported in the video's pixels.
    c = (np.asarray(tr.pose0.center) - ws.o) / ws.s
    rng = np.random.default_rng(3)
    for truth in [(2.0, -1.0, 1.01, 1.0), (4.0, -3.0, 1.02, 2.0), (4.0, -3.0, 1.02, 2.0), (4.0, -3.0, 1.02, 2.0)]:
        r = ws.result(tr.step(ws.frame(_noisy(_rigid(big, Pose(*truth, center=tuple(c))), rng))))
    tx, ty, s, roll = r.pose
    assert abs(tx - 4.0) < 0.6 and abs(ty + 3.0) < 0.6 and abs(s / 1.02 - 1) < 0.004 and abs(roll - 2.0) < 0.3
    moved = Pose(*r.pose, center=tuple(c)).apply(lm0)
    assert np.sqrt(((r.landmarks_px - moved) ** 2).sum(1).mean()) < 1.0
    with pytest.raises(EstimationError):
        ws.frame(big[:-4])


def test_frames_of_every_documented_type_read_alike_and_others_are_one_clear_error(scene):
    """uint8, uint16 and float [0, 1] frames of one image are one image to the tracker; a float
    frame of 0..255, NaN, other types or shapes and a blank placement frame are refused with one
    readable EstimationError before the tracker's state moves."""
    from solver.estimation import WorkingScale

    model, physics, placement, ref = scene
    moved = _noisy(_rigid(ref, Pose(1.5, -1.0, 1.0, 0.5, center=(200.0, 200.0))),
                   np.random.default_rng(4))
    results = []
    for as_type in (lambda g: g, lambda g: g.astype(np.uint16) * 257,
                    lambda g: g.astype(np.float32) / 255, lambda g: (g / 255.0)[..., None]):
        tr = FaceTracker(model, physics, placement, as_type(ref), 30.0, iterations=1)
        results.append(tr.step(as_type(moved)))
    for r in results[1:]:
        assert np.abs(r.landmarks_px - results[0].landmarks_px).max() < 0.02
    tr = FaceTracker(model, physics, placement, ref, 30.0, iterations=1)
    nan = ref.astype(np.float32) / 255
    nan[5, 5] = np.nan
    for bad, message in ((ref.astype(np.float32), "in \\[0, 1\\], got 0..255"),
                         (nan, "NaN"), (ref.astype(np.int64), "dtype int64"),
                         (ref > 128, "dtype bool"), (ref[0], "shape"),
                         (np.dstack([ref] * 4), "shape")):
        with pytest.raises(EstimationError, match=message):
            tr.step(bad)
        with pytest.raises(EstimationError, match=message):
            WorkingScale(placement, 200).frame(bad)
    assert tr.frames == 0
    with pytest.raises(EstimationError, match="one flat grey level"):
        FaceTracker(model, physics, placement, np.zeros_like(ref), 30.0)


def test_insertion_calibration_converges_to_the_shift_that_made_the_motion(scene):
    """``calibrate_insertions``: frames whose measured motion is exactly the responses of moved
    insertions, ``(U + ∂U/∂s · s*) a``, calibrate the shifts to ``s*`` and keep them there frame
    after frame — each frame's residual is against the responses calibrated so far, so the
    normal equations must add back what the current shift already explains (without it the
    estimate falls to s*/N after N such frames).  The prior is made negligible here."""
    from solver.actuators import ACTUATOR_INDEX, N_ACTUATORS
    from solver.physics import calibrated_responses
    model, physics, placement, ref = scene
    tr = FaceTracker(model, physics, placement, ref, 30.0, calibrate_insertions=True,
                     insertion_prior=10.0, insertion_deflation=1.0)
    a = np.zeros(N_ACTUATORS)
    true_shift = np.zeros((N_ACTUATORS, 2))
    for name, act, shift in (("zygomatic_major_l", 1.0, (-0.06, 0.02)),
                             ("zygomatic_major_r", 0.8, (0.04, 0.05)),
                             ("frontalis_medial_l", 0.6, (0.0, -0.05))):
        a[ACTUATOR_INDEX[name]] = act
        true_shift[ACTUATOR_INDEX[name]] = shift
    U = calibrated_responses(model, physics, true_shift)
    mi = tr.meas_idx
    tr.last_measurement = (U @ a).reshape(-1, 3)[mi, :2] @ tr.L.T
    ones = np.ones(len(mi))
    tr._last_info_px, tr._last_robust = (ones, 0.0 * ones, ones), None
    for frame in range(6):
        tr._update_insertion_shift(a)
        np.testing.assert_allclose(tr.insertion_shift, true_shift, atol=2e-3, err_msg=f"frame {frame}")
    np.testing.assert_allclose(tr.muscle_responses @ a, U @ a, atol=1e-3)


def test_the_readme_streaming_example_gives_the_command_lines_numbers(tmp_path, monkeypatch):
    """README's "The streaming API" block, run as written on a clip made here (the video and
    landmark names replaced), gives exactly ``run_conversion``'s actuations and landmarks."""
    import re
    from pathlib import Path

    import cv2

    from solver import roundtrip
    from solver.landmarks import LandmarkSet, save_landmarks, load_landmarks
    from solver.pipeline import run_conversion

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    code = re.search(r"<!-- streaming-api-example -->\n```python\n(.*?)```", readme, re.S).group(1)
    model = generic_face()
    placement = roundtrip.place_face(model, roundtrip.ASTRONAUT_LANDMARKS, roundtrip.ASTRONAUT_SIZE)
    clip = roundtrip.make_clip("smile", roundtrip.astronaut_frame(), model, placement,
                               face_physics(model), 25.0, frames=8, codec=False, head=False)
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0,
                             roundtrip.ASTRONAUT_SIZE)
    for f in clip.frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    lm = tmp_path / "clip.landmarks.json"
    save_landmarks(lm, LandmarkSet(0, roundtrip.ASTRONAUT_SIZE, dict(roundtrip.ASTRONAUT_LANDMARKS)))
    code = code.replace('"take.mp4"', repr(str(video))).replace('"take.landmarks.json"', repr(str(lm)))
    printed = []
    namespace = {"print": lambda *args: printed.append(args)}
    exec(compile(code, "README.md", "exec"), namespace)
    reference = run_conversion(video, load_landmarks(lm, roundtrip.ASTRONAUT_SIZE), quality="fast")
    assert [p[0] for p in printed] == list(reference.frames[1:])
    r = namespace["r"]                       # the last frame's result
    np.testing.assert_array_equal(r.actuations.astype(np.float32), reference.actuations[-1])
    np.testing.assert_allclose(r.landmarks_px, reference.landmarks_px[-1], atol=1e-4)
    assert all(p[-1] for p in printed)        # every frame tracked
