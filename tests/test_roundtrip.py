"""Round trip (issue 5), short: a smile made by a perturbed face is recovered by the generic one.

The full table (7 cases, 40 frames, with same-model rows) is ``benchmarks/bench_roundtrip.py``.
"""
import numpy as np
import pytest

from solver.facemodel import generic_face
from solver.physics import face_physics
from solver.placement import fit_face
from solver.roundtrip import analyse, astronaut_frame, make_clip, perturbed_face, scores

# The hand-placed fixture on astronaut_frame() (subject's LEFT = image RIGHT) lives beside the
# frame it belongs to.
from solver.roundtrip import ASTRONAUT_LANDMARKS as LANDMARKS  # noqa: E402


@pytest.fixture(scope="module")
def perturbed():
    """The generic face on astronaut_frame() and a generator: a finer mesh with moved insertions
    and other stiffness (physics of its own), fitted to the same landmarks."""
    model = generic_face()
    physics = face_physics(model)
    ref = astronaut_frame()
    size = (ref.shape[1], ref.shape[0])
    gm, gph = perturbed_face(1.2, insertion_shift=0.1, stiffness=0.2)
    return model, physics, ref, fit_face(model, LANDMARKS, size), gm, gph, fit_face(gm, LANDMARKS, size)


@pytest.mark.slow
def test_perturbed_smile_round_trip(perturbed, tmp_path):
    model, physics, ref, placement, gm, gph, gpl = perturbed
    assert len(gm.vertices) > len(model.vertices)
    assert not np.allclose(gph.U.max(0), physics.U.max(0))
    clip = make_clip("smile", ref, gm, gpl, gph, 30.0, frames=26, seed=3, workdir=tmp_path)
    tracker, out = analyse(clip, model, physics, placement, 30.0)
    s = scores(clip, out, tracker)
    assert s["frames_failed"] == 0
    # Pose goals (0.3 px, 0.3°, 0.3%) hold; image motion within twice the landmark goal here
    # (the benchmark reports the goal itself per case).
    assert s["pose_t"] <= 0.3 and s["pose_r"] <= 0.3 and s["pose_s"] <= 0.3
    assert s["lm_rms"] <= 2 * s["lm_goal"], s
    assert s["lm_rms"] < 0.5 * s["lm_motion_rms"]          # far better than reporting "no motion"
    # The smile's own group (lip corner up) follows the truth over time.
    assert s["r"][1] >= 0.9
    # The jaw did not move.
    assert s["leak"][6] <= 0.15
    # No inverse crime: the true motion is outside the analyser's shape keys' span (the best fit
    # of U a to it leaves a tenth of a pixel), and the flow's own measurement is finite.
    assert s["v_span_rms"] > 0.1, s["v_span_rms"]
    assert np.isfinite(s["v_measured_rms"]) and s["v_measured_rms"] < 1.0
    # The reported displacements add the measured motion the muscles do not explain: closer to
    # the truth than the shape keys alone, whose landmarks are the reported ones.
    assert s["v_rms"] < 0.9 * s["v_muscles_rms"], s
    assert s["lm_observed_rms"] < s["lm_rms"], s


@pytest.mark.slow
def test_residual_pass_brings_the_reported_displacements_closer_and_leaves_the_estimate(perturbed, tmp_path):
    """``residual_pass``: a disgust made by a perturbed face is measured once more around the
    displacements the share reports.  The flow's measurement and the reported displacements come
    closer to the truth; the actuations, landmarks and pose are exactly those without the pass."""
    model, physics, ref, placement, gm, gph, gpl = perturbed
    clip = make_clip("disgust", ref, gm, gpl, gph, 30.0, frames=26, seed=3, workdir=tmp_path)
    runs = []
    for on in (False, True):
        tracker, out = analyse(clip, model, physics, placement, 30.0, residual_pass=on)
        runs.append((out, scores(clip, out, tracker)))
    (out_off, off), (out_on, on) = runs
    for key in ("actuations", "landmarks_px", "pose"):
        assert np.array_equal(out_off[key], out_on[key]), key
    assert on["v_measured_rms"] < off["v_measured_rms"] - 0.005, (off, on)
    assert on["v_rms"] < off["v_rms"] - 0.005, (off, on)


@pytest.mark.slow
def test_displacements_follow_the_skin_sliding_over_the_fixed_nodes(perturbed, tmp_path):
    """Anger's procerus drags the skin over the nasal root down; the generator's finer mesh ends
    its fixed bridge lower than the generic face, so some of the analyser's fixed nodes sit on
    moving skin.  ``residual_on_fixed`` reports the measured share there: the displacements at
    the fixed nodes come closer to the truth, and the actuations, landmarks and pose (fitted to
    those nodes either way) are exactly those without it."""
    import cv2
    model, physics, ref, placement, gm, gph, gpl = perturbed
    from solver.pipeline import quality_preset
    clip = make_clip("anger", ref, gm, gpl, gph, 30.0, frames=26, seed=3, workdir=tmp_path)
    _, options = quality_preset("accurate")
    errors, outs = [], []
    for on in (False, True):
        tracker, out = analyse(clip, model, physics, placement, 30.0, **dict(options, residual_on_fixed=on))
        fi = tracker.fixed_idx
        vpx = tracker.mapping.vertex_px[fi]
        x0, y0 = clip.box[0], clip.box[1]
        truth = np.stack([cv2.remap(f, (vpx[:, 0] - x0).astype(np.float32)[None],
                                    (vpx[:, 1] - y0).astype(np.float32)[None], cv2.INTER_LINEAR)[0]
                          for f in clip.field])
        est = out["displacements"][:, fi, :2] @ tracker.L.T
        errors.append(float(np.sqrt(((est - truth) ** 2).sum(-1).mean())))
        outs.append(out)
    for key in ("actuations", "landmarks_px", "pose"):
        assert np.array_equal(outs[0][key], outs[1][key]), key
    assert not np.abs(outs[0]["displacements"][:, tracker.fixed_idx]).any()
    # (0.328 → 0.317 px on this clip: the flow sees a tenth of the 4 px the skin slides at the
    # bridge's edge, where it is squeezed to half its length within 2 px — see BENCHMARKS.md)
    assert errors[1] < 0.985 * errors[0], errors


@pytest.mark.slow
def test_same_model_smile_has_no_crosstalk_into_inactive_groups(tmp_path):
    """With the analysing face itself generating the clip, the only errors are the flow's and the
    codec's: the feed-forward's sparsity prior keeps them out of the groups the smile does not use
    (on this clip the plain bounded fit, ``EstimatorOptions(sparsity=0)``, puts 30% of the smile's
    peak into the mouth sphincter; with the prior < 5%)."""
    model = generic_face()
    physics = face_physics(model)
    ref = astronaut_frame()
    placement = fit_face(model, LANDMARKS, (ref.shape[1], ref.shape[0]))
    clip = make_clip("smile", ref, model, placement, physics, 30.0, frames=26, seed=3, workdir=tmp_path)
    tracker, out = analyse(clip, model, physics, placement, 30.0)
    s = scores(clip, out, tracker)
    assert s["frames_failed"] == 0
    assert max(s["leak"].values()) <= 0.15, s["leak"]
    assert all(v >= 0.9 for v in s["r"].values()), s["r"]
    # The clip is in the analyser's span (only the dynamics' transient is not static U a).
    assert s["v_span_rms"] < 0.05, s["v_span_rms"]
    assert s["lm_rms"] <= s["lm_goal"], s


@pytest.mark.slow
def test_noise_free_render_is_tracked_throughout(tmp_path):
    """A clip without camera noise or compression (a CG render; a duplicated frame is the same
    case) matches the synthesis perfectly while the face is still.  That frame must not become the
    confidence's reference: every frame with an expression would then look like a lost face
    (before the fix: 20 of these 26 frames were held at neutral, at confidence 0.1-0.2)."""
    model = generic_face()
    physics = face_physics(model)
    ref = astronaut_frame()
    placement = fit_face(model, LANDMARKS, (ref.shape[1], ref.shape[0]))
    clip = make_clip("anger", ref, model, placement, physics, 30.0, frames=26, seed=13, noise=0.0,
                     codec=False, head=False, workdir=tmp_path)
    tracker, out = analyse(clip, model, physics, placement, 30.0)
    s = scores(clip, out, tracker)
    assert s["frames_failed"] == 0, out["confidence"].round(2)
    # The landmarks follow the expression (held at neutral they were 0.9 of its motion RMS off);
    # how closely is the benchmark's business (bench_roundtrip.py).
    assert s["lm_rms"] < 0.5 * s["lm_motion_rms"], s


@pytest.mark.slow
def test_default_preset_follows_angers_small_brow_and_lid_motions(tmp_path):
    """Anger (AU4 + AU7 + AU23) moves small patches: the inner brows together and down, the lids
    squeezed.  The default preset (``fast``: one pass at up to 200 px) analyses it with the finest
    flow window σ 5 px and the shared prior of a muscle's parts; with the σ 7 window and a prior per
    part its landmarks were 0.76-0.79 px off on this clip and two other noise seeds (now 0.40-0.46)."""
    from solver.pipeline import quality_preset
    model = generic_face()
    physics = face_physics(model)
    ref = astronaut_frame()
    placement = fit_face(model, LANDMARKS, (ref.shape[1], ref.shape[0]))
    clip = make_clip("anger", ref, model, placement, physics, 30.0, frames=26, seed=13, workdir=tmp_path)
    _, options = quality_preset("fast")
    tracker, out = analyse(clip, model, physics, placement, 30.0, **options)
    s = scores(clip, out, tracker)
    assert s["frames_failed"] == 0
    assert s["lm_rms"] <= 0.6, s
    assert all(v >= 0.9 for v in s["r"].values()), s["r"]


def test_generator_inverts_a_strong_stretch_exactly():
    """The clip generator's backward warp solves p + D(p) = q where the plain fixed-point
    iteration diverges: a strip lifted 8 px above a still one 3 px below it (gradient above 2 —
    the skin above a lid under a raised brow)."""
    from solver.roundtrip import invert_displacement

    h, w = 60, 40
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    lift = -8.0 / (1.0 + np.exp((ys - 30.0) / 0.75))          # 8 px up above y = 30, 0 below
    field = np.stack([np.zeros_like(lift), lift], -1).astype(np.float32)
    assert np.abs(np.gradient(lift, axis=0)).max() > 2.0
    q = np.stack([xs, ys], -1)[5:55]
    p = invert_displacement(field, (0, 0), q)
    import cv2
    d = cv2.remap(field, p[..., 0].astype(np.float32), p[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    residual = np.hypot(*(p + d - q).transpose(2, 0, 1))
    assert residual.max() < 0.1, residual.max()     # well under the round trip's 0.25 px goals
    # the fixed-point iteration alone, as the generator had it, misses by pixels
    p_fp = q.copy()
    for _ in range(6):
        p_fp = q - cv2.remap(field, p_fp[..., 0].astype(np.float32), p_fp[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR)
    d = cv2.remap(field, p_fp[..., 0].astype(np.float32), p_fp[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    assert np.hypot(*(p_fp + d - q).transpose(2, 0, 1)).max() > 1.0


def test_skin_under_a_fold_is_not_shown_by_the_frame():
    """``shown_by_frame``: where the generating map folds (a strip pushed 6 px down over the still
    one below it, det(I + ∇D) = −1 at the crease), two points land on one pixel and at most one of
    them is shown; away from the fold every point is."""
    from solver.roundtrip import shown_by_frame

    h, w = 60, 20
    ys = np.mgrid[0:h, 0:w][0].astype(np.float64)
    push = 6.0 / (1.0 + np.exp((ys - 30.0) / 0.75))
    field = np.stack([np.zeros_like(push), push], -1).astype(np.float32)
    assert (1.0 + np.gradient(push, axis=0)).min() < 0.0
    y = np.arange(10.0, 50.0, 0.05)
    pts = np.stack([np.full_like(y, 10.0), y], 1)
    disp = np.stack([np.zeros_like(y), 6.0 / (1.0 + np.exp((y - 30.0) / 0.75))], 1)
    shown = shown_by_frame(field, (0, 0), pts, disp)
    far = (y < 18.0) | (y > 42.0)
    assert shown[far].all()
    assert (~shown).sum() > 20                          # the fold hides skin
    img = y + disp[:, 1]
    for i in np.flatnonzero(shown):
        twins = (np.abs(img - img[i]) < 0.02) & (np.abs(y - y[i]) > 1.0)
        assert not shown[twins].any(), (y[i], y[twins & shown])


@pytest.mark.slow
def test_insertion_calibration_finds_the_moved_insertions(perturbed, tmp_path):
    """``calibrate_insertions`` (the ``accurate`` preset): on a smile made by the perturbed face,
    the calibrated shifts of the active zygomatic majors point where the generator moved them and
    go at least half of the way (measured: cosines 0.97 / 0.95, three quarters and four fifths of
    the length; a sixth before the normal equations were in the shift from the generic
    insertions, ``FaceTracker._update_insertion_shift``), and the landmarks come closer
    to the truth.  Every frame's
    reported landmarks are those of the final calibrated responses (the shape keys) — as the
    .blend shows them."""
    import copy

    from solver.actuators import ACTUATOR_INDEX
    from solver.facemodel import FaceShape
    from solver.muscles import muscle_length
    from solver.physics import calibrated_responses
    from solver.pipeline import QUALITY_PRESETS
    from solver.pose import Pose
    from solver.roundtrip import insertion_offsets

    model, physics, ref, placement, gm, gph, gpl = perturbed
    clip = make_clip("smile", ref, gm, gpl, gph, 30.0, frames=26, seed=3, workdir=tmp_path)
    runs = {}
    for on in (False, True):
        opts = copy.deepcopy(QUALITY_PRESETS["accurate"])
        opts["calibrate_insertions"] = on
        tracker, out = analyse(clip, model, physics, placement, 30.0, **opts)
        runs[on] = (tracker, out, scores(clip, out, tracker))
    tracker, out, cal = runs[True]
    plain = runs[False][2]
    assert runs[False][0].insertion_shift is None
    fine = generic_face(FaceShape(density=1.2))
    truth = insertion_offsets(fine, seed=1, insertion_shift=0.1)
    for name in ("zygomatic_major_l", "zygomatic_major_r"):
        mu = fine.muscles[ACTUATOR_INDEX[name]]
        t = truth[name] / muscle_length(mu)
        e = tracker.insertion_shift[ACTUATOR_INDEX[name]]
        assert t @ e / (np.linalg.norm(t) * np.linalg.norm(e)) > 0.9, (name, t, e)
        assert 0.5 * np.linalg.norm(t) < np.linalg.norm(e) <= 0.1 + 1e-12, (name, t, e)
    assert cal["lm_rms"] < plain["lm_rms"], (plain["lm_rms"], cal["lm_rms"])
    U = tracker.muscle_responses
    assert not np.allclose(U, physics.U)
    for t in (5, 13, 25):
        d = (U @ out["actuations"][t]).reshape(-1, 3)[tracker.lm_idx, :2] @ tracker.L.T
        want = Pose(*out["pose"][t], center=tracker.pose0.center).apply(
            tracker.mapping.vertex_px[tracker.lm_idx] + d)
        np.testing.assert_allclose(out["landmarks_px"][t], want, atol=1e-6)
    # A conversion keeps each frame's residual against the final keys: with them it adds up to the
    # displacements the frame reported (its keys rebuilt from its shifts).
    mi, a, shifts = tracker.residual_idx, out["actuations"], out["insertion_shift"]
    reported = out["displacements"][:, mi, :2]
    then = np.stack([(calibrated_responses(model, physics, shifts[t]) @ a[t]).reshape(-1, 3)[mi, :2]
                     for t in range(len(a))])
    residual = tracker.recalibrated_residual(reported - then, a, shifts)
    final = (a @ U.T).reshape(len(a), -1, 3)[:, mi, :2]
    np.testing.assert_allclose(residual + final, reported, atol=1e-4)
