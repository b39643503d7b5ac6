"""A conversion result in a scene (issue 6): the .blend reproduces the landmarks, replace-on-rerun,
Analyze (worker, progress, cancel, apply), Load FACS+ Result, undo, preferences."""
from __future__ import annotations

import importlib
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import media
from solver.actuators import ACTUATION_RANGE, ACTUATOR_IDS, LANDMARK_NAMES

W, H, N_FRAMES, FPS = 320, 240, 40, 25.0


def scene_io(addon):
    return importlib.import_module(addon.__name__ + ".facsplus_addon.scene")


def analysis_ops(addon):
    return importlib.import_module(addon.__name__ + ".operators.analysis")


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("blender_conversion")
    return media.write_clip(d / "take.mp4", media.textured_frames(N_FRAMES, (W, H), shift=0.3), FPS)


@pytest.fixture(scope="module")
def model():
    from solver.facemodel import generic_face

    return generic_face()


@pytest.fixture(scope="module")
def physics(model):
    from solver.physics import face_physics

    return face_physics(model)


def _r(deg):
    t = np.radians(deg)
    return np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])


def expected_landmarks(model, physics, placement, actuations, pose) -> np.ndarray:
    """The team brief's formula, written out independently of facsplus_addon.scene."""
    idx = [model.landmarks[n] for n in LANDMARK_NAMES]
    fixed_px = placement.project(placement.vertices[model.fixed])
    c = fixed_px.mean(axis=0)
    out = []
    for a, (tx, ty, k, rho) in zip(actuations, pose):
        v = placement.vertices + (physics.U @ np.clip(a, *ACTUATION_RANGE)).reshape(-1, 3)
        p = placement.project(v[idx])
        out.append(c + np.array([tx, ty]) + k * (p - c) @ _r(rho).T)
    return np.array(out)


def synthetic_result(model, physics, clip, *, seed=0, first=4, last=N_FRAMES - 1, actuations=None):
    """A ConversionResult built from generic_face + a placement + actuations + a pose sequence."""
    from solver.pipeline import ConversionResult
    from solver.placement import fit_face
    from solver.video import probe_video

    rng = np.random.default_rng(seed)
    info = probe_video(clip)
    # landmarks: the generic face under a known similarity, nudged so the non-rigid warp acts
    s, roll, t = 0.9 + 0.2 * rng.random(), rng.uniform(-8, 8), np.array([W / 2 + 6, H / 2 - 4])
    v = model.vertices
    pts = {n: tuple(t + s * _r(roll) @ np.array([v[model.landmarks[n], 0], -v[model.landmarks[n], 1]])
                    + rng.normal(0, 1.0, 2)) for n in LANDMARK_NAMES}
    placement = fit_face(model, pts, (W, H), frame=first)
    frames = np.arange(first, last + 1)
    T = len(frames)
    actuations_override = actuations
    smooth = np.cumsum(rng.normal(0, 0.08, (T, 36)), axis=0)
    actuations = np.clip(smooth, -0.4, 1.0)
    actuations[0] = 0.0                       # the placement frame is neutral
    actuations[T // 2, ACTUATOR_IDS.index("jaw_drop")] = 1.8   # beyond the range: clipped to 1.5
    if actuations_override is not None:
        actuations = np.asarray(actuations_override, dtype=np.float64)
    pose = np.c_[np.cumsum(rng.normal(0, 0.8, (T, 2)), axis=0),
                 1.0 + np.cumsum(rng.normal(0, 0.004, T)), np.cumsum(rng.normal(0, 0.6, T))]
    pose[0] = (0.0, 0.0, 1.0, 0.0)
    lm = expected_landmarks(model, physics, placement, actuations, pose)
    n = len(v)
    return ConversionResult(
        video=info, frames=frames, timestamps=frames / FPS, actuations=actuations.astype(np.float32),
        modal=np.zeros((T, physics.modes.shape[1]), np.float32),
        stored_displacements=(actuations @ physics.U.T).reshape(T, n, 3).astype(np.float32),
        landmarks_px=lm.astype(np.float32), pose=pose, innovation=np.zeros(T, np.float32),
        confidence=np.ones(T, np.float32), success=np.ones(T, bool), placement=placement,
        model=model, physics=physics)


def test_reopened_blend_reproduces_landmarks(empty_scene, addon, model, physics, clip, tmp_path):
    import bpy
    from bpy_extras import anim_utils

    sio = scene_io(addon)
    result = synthetic_result(model, physics, clip)
    result.success[13:16] = False       # video frames 17..19 lost: markers at 18 and 21
    sio.write_conversion(bpy.context.scene, result)
    path = tmp_path / "take.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True, check_existing=False)
    bpy.context.preferences.filepaths.use_scripts_auto_execute = False   # drivers run without Python
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    face = sio.face_object(scene)
    assert scene.camera is not None and scene.camera.data.type == 'ORTHO'
    assert (scene.render.resolution_x, scene.render.resolution_y) == (W, H)
    assert (scene.frame_start, scene.frame_end) == (1, N_FRAMES)
    assert {s.type for s in scene.sequence_editor.strips_all} == {'MOVIE'}
    # keyframes: one slotted action, 36 actuation + 9 transform curves, one key per frame
    ad = face.animation_data
    cbag = anim_utils.animdata_get_channelbag_for_assigned_slot(ad)
    assert ad.action.name == sio.RESULT_ACTION and len(cbag.fcurves) == 36 + 9
    for fc in cbag.fcurves:
        frames = np.empty(len(fc.keyframe_points) * 2, np.float32)
        fc.keyframe_points.foreach_get("co", frames)
        np.testing.assert_array_equal(frames[::2], result.frames + 1)   # video i -> scene i + 1
    drivers = face.data.shape_keys.animation_data.drivers
    assert len(drivers) == 36 and all(fc.driver.is_simple_expression for fc in drivers)
    markers = sorted((m.name, m.frame) for m in scene.timeline_markers)
    assert markers == sorted([("FACS+ placement", 5), ("FACS+ lost", 18), ("FACS+ found", 21)])
    # every frame: the projected landmark vertices land on the result's landmarks_px
    worst = 0.0
    for row, i in enumerate(result.frames):
        scene.frame_set(int(i) + 1)
        got = sio.evaluated_landmarks_px(scene, face)
        worst = max(worst, np.abs(got - result.landmarks_px[row]).max())
    assert worst < 0.5, f"worst landmark error {worst:.3f} px"
    assert worst < 0.05   # in practice float32 rounding only


def test_rerun_replaces_the_earlier_result(empty_scene, addon, model, physics, clip):
    import bpy
    from bpy_extras import anim_utils

    sio = scene_io(addon)
    scene = bpy.context.scene
    keep = bpy.data.objects.new("user object", None)
    scene.collection.objects.link(keep)
    sio.write_conversion(scene, synthetic_result(model, physics, clip, seed=1))
    first = sio.scene_state()
    second_result = synthetic_result(model, physics, clip, seed=2, first=10, last=30)
    sio.write_conversion(scene, second_result)
    second = sio.scene_state()
    assert second["datablocks"] == first["datablocks"], "no duplicates, nothing orphaned"
    assert second["strips"] == first["strips"]
    assert not [n for names in second["datablocks"].values() for n in names if n.endswith(".001")]
    face = sio.face_object(scene)
    cbag = anim_utils.animdata_get_channelbag_for_assigned_slot(face.animation_data)
    fc = cbag.fcurves.find('["facsplus_act_zygomatic_major_l"]')
    assert len(fc.keyframe_points) == 21 and fc.keyframe_points[0].co.x == 11
    j = ACTUATOR_IDS.index("zygomatic_major_l")
    values = np.array([k.co.y for k in fc.keyframe_points])
    np.testing.assert_allclose(values, second_result.actuations[:, j], atol=1e-6)
    assert scene.objects.get("user object") is not None
    assert second["markers"] == [("FACS+ placement", 11)]   # the first run's markers are gone
    scene.frame_set(21)
    got = sio.evaluated_landmarks_px(scene, face)
    assert np.abs(got - second_result.landmarks_px[10]).max() < 0.05


def test_result_into_a_scene_with_an_imported_and_fitted_face(empty_scene, addon, model, physics, clip):
    """Analyze in the UI: the imported clip and the user's face are reused, not duplicated."""
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    bpy.ops.facsplus.add_face()
    face = sio.face_object()
    names = sio.datablock_names()
    result = synthetic_result(model, physics, clip, seed=3)
    sio.write_conversion(bpy.context.scene, result, face=face)
    after = sio.datablock_names()
    assert after["objects"] == names["objects"] and after["movieclips"] == names["movieclips"]
    assert after["actions"] - names["actions"] == {sio.RESULT_ACTION}
    assert sio.face_object() == face
    bpy.context.scene.frame_set(int(result.frames[5]) + 1)
    got = sio.evaluated_landmarks_px(bpy.context.scene, face)
    assert np.abs(got - result.landmarks_px[5]).max() < 0.05


def test_bad_result_changes_nothing(empty_scene, addon, model, physics, clip):
    import bpy

    sio = scene_io(addon)
    sio.write_conversion(bpy.context.scene, synthetic_result(model, physics, clip, seed=4))
    before = sio.scene_state()
    bad = synthetic_result(model, physics, clip, seed=5)
    bad.pose = bad.pose[:-3]
    with pytest.raises(sio.SceneError, match="do not match"):
        sio.write_conversion(bpy.context.scene, bad)
    assert sio.scene_state() == before


def test_undo_restores_the_scene_before_a_result(empty_scene, addon, model, physics, clip):
    """What works headless in the bpy module: ed.undo_push + ed.undo (global memfile undo)."""
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    bpy.ops.ed.undo_push(message="before result")
    before = sio.scene_state()
    sio.write_conversion(bpy.context.scene, synthetic_result(model, physics, clip, seed=6))
    bpy.ops.ed.undo_push(message="FACS+ result")
    assert sio.scene_state() != before
    assert bpy.ops.ed.undo() == {'FINISHED'}
    assert sio.scene_state() == before
    assert bpy.ops.ed.redo() == {'FINISHED'}
    assert sio.RESULT_RECORD in bpy.context.scene


# ---------------------------------------------------------------------------------------------
# Analyze: the worker (plain Python), progress, cancel, the apply/cancel steps
# ---------------------------------------------------------------------------------------------
def _landmarks_for(clip_path, model):
    """Hand-style landmarks for the generated clip (the astronaut's face is found automatically
    too, but a fixed set keeps the run independent of the detector)."""
    from solver.landmarks import parse_landmarks
    from solver.placement import detect_landmarks
    from solver.video import read_frames, to_gray

    gray = to_gray(next(read_frames(clip_path, 0, 0))[2])
    pts = detect_landmarks(gray)
    return parse_landmarks({"frame": 0, "image_size": [W, H],
                            "points": {k: list(map(float, v)) for k, v in pts.items()}}, (W, H))


@pytest.fixture(scope="module")
def long_clip(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("blender_worker")
    return media.write_clip(d / "long.mp4", media.textured_frames(240, (W, H), shift=0.1), FPS)


def test_worker_reports_progress_and_result(addon, clip, model, physics):
    from solver.pipeline import run_conversion

    worker = importlib.import_module(addon.__name__ + ".facsplus_addon.worker")
    seen = []
    job = worker.Job(run_conversion, str(clip), _landmarks_for(clip, model), None, None)
    original = job._progress

    def spy(done, total, fps):
        seen.append((done, total, fps))
        original(done, total, fps)

    job._progress = spy
    job.start()
    status, result = job.wait(120)
    assert status == "ok", job.traceback
    assert len(result.frames) == N_FRAMES
    assert [d for d, _, _ in seen] == list(range(1, N_FRAMES + 1))
    assert all(t == N_FRAMES for _, t, _ in seen) and seen[-1][2] > 0
    assert job.fraction == 1.0 and "frames/s" in job.status_text()


def test_worker_stops_within_half_a_second_of_cancel(addon, long_clip, model, physics):
    from solver.pipeline import run_conversion

    worker = importlib.import_module(addon.__name__ + ".facsplus_addon.worker")
    job = worker.Job(run_conversion, str(long_clip), _landmarks_for(long_clip, model), None, None)
    job.start()
    deadline = time.perf_counter() + 60
    while job.done < 5 and time.perf_counter() < deadline and job.poll() is None:
        time.sleep(0.01)
    assert job.done >= 5 and job.poll() is None, "the job must be mid-run when cancelled"
    t0 = time.perf_counter()
    job.cancel()
    outcome = job.wait(5.0)
    stopped = (job.finished_at or time.perf_counter()) - t0
    assert outcome == ("cancelled", None)
    assert stopped < 0.5, f"took {stopped:.3f} s to stop"
    assert job.done < job.total
    assert not [t for t in threading.enumerate() if t.name.startswith("facsplus-")], \
        "worker and decoder threads must end"


def test_worker_hands_errors_back(addon, tmp_path):
    from solver.pipeline import run_conversion
    from solver.video import VideoError

    worker = importlib.import_module(addon.__name__ + ".facsplus_addon.worker")
    (tmp_path / "x.txt").write_text("no video")
    status, exc = worker.Job(run_conversion, str(tmp_path / "x.txt"), None, None, None).start().wait(30)
    assert status == "error" and type(exc).__name__ == VideoError.__name__
    assert "not a readable video" in str(exc)


def test_cancel_step_leaves_the_scene_as_before(empty_scene, addon, long_clip, model):
    import bpy

    sio, ops = scene_io(addon), analysis_ops(addon)
    bpy.ops.facsplus.import_video(filepath=str(long_clip))
    bpy.ops.facsplus.place_landmarks()
    before = sio.scene_state()
    job = ops.make_job(ops.conversion_inputs(bpy.context.scene)).start()
    settings = bpy.context.scene.facsplus
    settings.running, settings.progress = True, 0.3     # what modal() shows meanwhile
    while job.done < 2 and job.poll() is None:
        time.sleep(0.01)
    ops.cancel_job(bpy.context, job)
    assert job.poll() == ("cancelled", None)
    assert sio.scene_state() == before
    assert not settings.running and settings.progress == 0.0 and settings.status == "cancelled"


def test_apply_step_writes_the_result_and_reapply_replaces_it(empty_scene, addon, clip, model):
    import bpy

    sio, ops = scene_io(addon), analysis_ops(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    bpy.ops.facsplus.place_landmarks()
    bpy.ops.facsplus.fit_face()
    face = sio.face_object()
    fitted = sio.face_vertices_local(face)
    job = ops.make_job(ops.conversion_inputs(bpy.context.scene)).start()
    status, result = job.wait(120)
    assert status == "ok", job.traceback
    ops.apply_result(bpy.context, result)
    first = sio.scene_state()
    # the analysis fits from the same landmarks, so the user's fitted face is unchanged
    np.testing.assert_allclose(sio.face_vertices_local(face), fitted, atol=1e-7)
    ops.apply_result(bpy.context, result)
    assert sio.scene_state() == first
    # the real estimator's landmarks are reproduced by the scene (the brief's contract)
    scene = bpy.context.scene
    for row in (0, len(result.frames) // 2, len(result.frames) - 1):
        scene.frame_set(int(result.frames[row]) + 1)
        got = sio.evaluated_landmarks_px(scene, face)
        assert np.abs(got - result.landmarks_px[row]).max() < 0.5


def test_analyze_execute_runs_synchronously(empty_scene, addon, clip):
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    bpy.context.scene.facsplus.use_range = True
    bpy.context.scene.facsplus.start, bpy.context.scene.facsplus.end = 0, 9
    bpy.ops.ed.undo_push(message="before analyze")
    before = sio.scene_state()
    # no landmarks placed: automatic placement (the astronaut's face is found)
    assert bpy.ops.facsplus.analyze('EXEC_DEFAULT', True) == {'FINISHED'}
    rec = bpy.context.scene[sio.RESULT_RECORD]
    assert (rec["first_frame"], rec["last_frame"], rec["frames"]) == (0, 9, 10)
    face = sio.face_object()
    assert face.animation_data.action.name == sio.RESULT_ACTION
    assert bpy.ops.ed.undo() == {'FINISHED'}      # Analyze is one undo step
    assert sio.scene_state() == before


def test_analyze_bad_range_changes_nothing(empty_scene, addon, clip):
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    s = bpy.context.scene.facsplus
    s.use_range, s.start, s.end = True, 9, 3
    before = sio.scene_state()
    with pytest.raises(RuntimeError, match="frame range 9..3 is empty"):
        bpy.ops.facsplus.analyze()
    assert sio.scene_state() == before


# ---------------------------------------------------------------------------------------------
# Load FACS+ Result, preferences
# ---------------------------------------------------------------------------------------------
def test_load_result_bad_file_changes_nothing(empty_scene, addon, tmp_path):
    import bpy

    sio = scene_io(addon)
    (tmp_path / "junk.npz").write_bytes(b"not an archive")
    (tmp_path / "junk.csv").write_text("frame,timestamp\n0,0\n")
    for name, message in (("junk.npz", "not a FACS\\+ result archive"),
                          ("junk.csv", "junk.csv: not a FACS\\+ result .npz or CSV \\(no column "
                                       "success\\)$"),
                          ("missing.npz", "no such result file")):
        before = sio.scene_state()
        with pytest.raises(RuntimeError, match=message):
            bpy.ops.facsplus.load_result(filepath=str(tmp_path / name))
        assert sio.scene_state() == before


def test_preferences_set_cache_folder_threads_and_quality(addon, tmp_path, monkeypatch):
    import os

    import bpy

    props = importlib.import_module(addon.__name__ + ".facsplus_addon.properties")
    cache = importlib.import_module(addon.__name__ + ".solver.cache")
    pipeline = importlib.import_module(addon.__name__ + ".solver.pipeline")
    prefs = bpy.context.preferences.addons[addon.__name__].preferences
    monkeypatch.delenv("FACSPLUS_CACHE_DIR", raising=False)
    monkeypatch.delenv("FACSPLUS_QUALITY", raising=False)     # restored after the test
    monkeypatch.delenv("FACSPLUS_THREADS", raising=False)
    default = Path(props.default_cache_dir())
    assert default.is_dir() and Path(os.environ["BLENDER_USER_RESOURCES"]) in default.parents
    prefs.cache_dir = str(tmp_path / "mycache")
    assert cache.cache_dir() == tmp_path / "mycache"
    # a relative folder is made absolute once, not followed as the working directory changes
    monkeypatch.chdir(tmp_path)
    prefs.cache_dir = "relcache"
    assert prefs.cache_dir == str(tmp_path / "relcache") == str(cache.cache_dir())
    monkeypatch.chdir(tmp_path / "mycache")
    assert cache.cache_dir() == tmp_path / "relcache"
    prefs.cache_dir = ""
    assert cache.cache_dir() == default
    import cv2
    threads = cv2.getNumThreads()
    try:
        prefs.threads = 1
        pipeline._set_threads()
        assert cv2.getNumThreads() == 1
        prefs.threads = 2
        pipeline._set_threads()
        assert cv2.getNumThreads() == 2 and "FACSPLUS_THREADS" not in os.environ
        monkeypatch.setenv("FACSPLUS_THREADS", "1")            # the environment wins
        pipeline._set_threads()
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(threads)
    # Analysis quality: the preference is the default (fast as shipped) ...
    assert prefs.quality == "fast" and pipeline.quality_preset()[0] == "fast"
    prefs.quality = "accurate"
    assert pipeline.quality_preset() == ("accurate", pipeline.QUALITY_PRESETS["accurate"])
    # ... the shell's $FACSPLUS_QUALITY overrides it (``blender --command facsplus`` runs as the
    # variable says), and nothing is written to the environment
    monkeypatch.setenv("FACSPLUS_QUALITY", "fast")
    assert pipeline.quality_preset()[0] == "fast"
    monkeypatch.delenv("FACSPLUS_QUALITY")
    prefs.quality = "fast"
    assert pipeline.quality_preset()[0] == "fast" and "FACSPLUS_QUALITY" not in os.environ


def test_a_file_saved_during_analyze_opens_ready_to_analyze(empty_scene, addon, clip, tmp_path):
    """Ctrl-S while the worker runs saves the run's state with the scene; the opened file has no
    run, so it must show Analyze, not a progress bar nothing will end."""
    import bpy

    bpy.ops.facsplus.import_video(filepath=str(clip))
    settings = bpy.context.scene.facsplus
    settings.running, settings.progress, settings.status = True, 0.4, "frame 4/10"
    assert not bpy.ops.facsplus.analyze.poll()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "during.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "during.blend"))
    settings = bpy.context.scene.facsplus
    assert (settings.running, settings.progress, settings.status) == (False, 0.0, "")
    assert bpy.ops.facsplus.analyze.poll()


def test_load_result_applies_shell_outputs(empty_scene, addon, clip, model, tmp_path):
    """Load FACS+ Result: the .npz (--result) and the .csv of a shell run animate the face in an
    open scene exactly like Analyze (landmarks reproduced)."""
    import bpy

    from solver import outputs, pipeline

    sio = scene_io(addon)
    result = pipeline.run_conversion(str(clip), _landmarks_for(clip, model), 0, 14)
    meta = pipeline.metadata(result, facsplus_version="test", blender_version=bpy.app.version_string)
    paths = {"npz": tmp_path / "take.npz", "csv": tmp_path / "take.csv"}
    outputs.write_result(paths["npz"], result, meta)
    outputs.write_csv(paths["csv"], result)
    for kind, path in paths.items():
        bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
        bpy.ops.facsplus.import_video(filepath=str(clip))
        assert bpy.ops.facsplus.load_result(filepath=str(path)) == {'FINISHED'}, kind
        scene = bpy.context.scene
        face = sio.face_object(scene)
        for row in (0, 7, 14):
            scene.frame_set(int(result.frames[row]) + 1)
            got = sio.evaluated_landmarks_px(scene, face)
            assert np.abs(got - result.landmarks_px[row]).max() < 0.5, (kind, row)


@pytest.mark.slow
def test_render_through_the_camera_matches_the_projection(empty_scene, addon, model, physics,
                                                          clip, tmp_path):
    """Workbench render of a result frame: the face's silhouette is where the projection says
    (the camera frames the image exactly, not only for world_to_camera_view)."""
    import bpy
    import cv2

    sio = scene_io(addon)
    result = synthetic_result(model, physics, clip, seed=7)
    scene = bpy.context.scene
    sio.write_conversion(scene, result)
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = 'PNG'
    scene.render.image_settings.color_mode = 'RGBA'
    row = 12
    scene.frame_set(int(result.frames[row]) + 1)
    scene.render.filepath = str(tmp_path / "frame.png")
    bpy.ops.render.render(write_still=True)
    alpha = cv2.imread(scene.render.filepath, cv2.IMREAD_UNCHANGED)[:, :, 3]
    assert alpha.shape == (H, W)
    mask = alpha > 127
    # the projected mesh (contract formula) covers the same pixels as the rendered face
    face = sio.face_object(scene)
    ev = face.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = np.array([ev.matrix_world @ v.co for v in me.vertices])
    ev.to_mesh_clear()
    px = sio.world_to_pixel(co)
    ys, xs = np.nonzero(mask)
    np.testing.assert_allclose([xs.min(), xs.max(), ys.min(), ys.max()],
                               [px[:, 0].min(), px[:, 0].max(), px[:, 1].min(), px[:, 1].max()],
                               atol=1.5)
    for x, y in result.landmarks_px[row]:   # each landmark is on the skin (eye corners border
        xi, yi = int(round(x)), int(round(y))  # the openings: look at the 3x3 neighbourhood)
        assert mask[yi - 1:yi + 2, xi - 1:xi + 2].any()


def test_load_csv_that_starts_after_the_landmark_frame_uses_the_fitted_face(
        empty_scene, addon, clip, model, tmp_path):
    """A CSV whose first row is not the neutral placement frame holds no placement: the face the
    user fitted on the landmark frame supplies it (same landmarks, same deterministic fit)."""
    import bpy

    from solver import outputs, pipeline
    from solver.landmarks import save_landmarks

    sio = scene_io(addon)
    landmarks = _landmarks_for(clip, model)
    result = pipeline.run_conversion(str(clip), landmarks, 5, 14)
    assert result.frames[0] == 5
    outputs.write_csv(tmp_path / "late.csv", result)
    save_landmarks(tmp_path / "lm.json", landmarks)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    before = sio.scene_state()
    with pytest.raises(RuntimeError, match="Place and Fit the face"):
        bpy.ops.facsplus.load_result(filepath=str(tmp_path / "late.csv"))
    assert sio.scene_state() == before
    bpy.ops.facsplus.import_landmarks(filepath=str(tmp_path / "lm.json"))
    bpy.ops.facsplus.fit_face()
    assert bpy.ops.facsplus.load_result(filepath=str(tmp_path / "late.csv")) == {'FINISHED'}
    scene = bpy.context.scene
    face = sio.face_object(scene)
    for row in (0, 9):
        scene.frame_set(int(result.frames[row]) + 1)
        got = sio.evaluated_landmarks_px(scene, face)
        assert np.abs(got - result.landmarks_px[row]).max() < 0.5


# ---------------------------------------------------------------------------------------------
# Recognize (issue 7's Blender part): markers <class>#<k>:<phase>, fitted curves, panel record
# ---------------------------------------------------------------------------------------------
def smile_actuations(T=90, onset=20, fps=FPS, seed=0):
    """Neutral, then a smile with an exponential application, a hold and a release."""
    from solver.actuators import expression_actuations

    t = (np.arange(T) - onset) / fps
    rise = np.where(t > 0, 1 - np.exp(-np.maximum(t, 0) / 0.15), 0.0)
    fall = np.where(t > 1.2, np.exp(-np.maximum(t - 1.2, 0) / 0.2), 1.0)
    noise = np.random.default_rng(seed).normal(0, 0.004, (T, 36))
    a = np.outer(rise * fall, expression_actuations("smile", 0.8)) + noise
    a[0] = 0.0
    return a


@pytest.fixture(scope="module")
def clip90(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("blender_recognize")
    return media.write_clip(d / "smile.mp4", media.textured_frames(90, (W, H), shift=0.1), FPS)


def test_recognize_marks_phases_and_adds_fitted_curves(empty_scene, addon, model, physics, clip90):
    import bpy
    from bpy_extras import anim_utils

    from solver import analysis, recognition

    sio = scene_io(addon)
    result = synthetic_result(model, physics, clip90, first=0, last=89,
                              actuations=smile_actuations())
    sio.write_conversion(bpy.context.scene, result)
    scene = bpy.context.scene
    bpy.ops.ed.undo_push(message="before recognize")
    assert bpy.ops.facsplus.recognize() == {'FINISHED'}
    # expected, computed directly from the keyed (float32) actuations
    acts = result.actuations.astype(np.float32).astype(np.float64)
    series = recognition.ResultSeries(actuations=acts, frames=result.frames,
                                      timestamps=result.frames / FPS, metadata={})
    recs = recognition.recognise(series)
    assert [r.label for r in recs] == ["smile"]
    expected = sorted((n, f + 1) for n, f in recognition.timeline_markers(recs, result.frames))
    got = sorted((m.name, m.frame) for m in scene.timeline_markers if "#" in m.name)
    assert got == expected and [n for n, _ in got if n.startswith("smile#1:")]
    rec = scene[sio.RECOGNITION_RECORD].to_dict()
    ranking = rec["events"][0]["ranking"]
    assert max(ranking, key=ranking.get) == "smile" and len(ranking) == len(recs[0].ranking)
    # fitted curves beside the raw ones, on the same frames, in their own group
    face = sio.face_object(scene)
    cbag = anim_utils.animdata_get_channelbag_for_assigned_slot(face.animation_data)
    fits = {fc.data_path: fc for fc in cbag.fcurves if fc.data_path.startswith('["facsplus_fit_')}
    curves = analysis.fitted_curves(acts, series.timestamps, recs[0].event)
    assert set(fits) == {f'["facsplus_fit_{aid}"]' for aid in curves} and fits
    aid, (idx, y) = next(iter(curves.items()))
    fc = fits[f'["facsplus_fit_{aid}"]']
    assert fc.group.name == sio.FIT_GROUP
    keep = np.isfinite(y)
    np.testing.assert_allclose([k.co.x for k in fc.keyframe_points], result.frames[idx[keep]] + 1)
    np.testing.assert_allclose([k.co.y for k in fc.keyframe_points], y[keep], atol=1e-5)
    # rerun: same markers and curves, nothing duplicated; a new result clears them
    state = sio.scene_state()
    assert bpy.ops.facsplus.recognize() == {'FINISHED'}
    assert sio.scene_state() == state
    sio.write_conversion(scene, result)
    assert not [m for m in scene.timeline_markers if "#" in m.name]
    assert sio.RECOGNITION_RECORD not in scene
    assert not [k for k in sio.face_object(scene).keys() if k.startswith("facsplus_fit_")]


def test_recognize_without_a_result_changes_nothing(empty_scene, addon):
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.add_face()
    before = sio.scene_state()
    with pytest.raises(RuntimeError, match="has no FACS\\+ result"):
        bpy.ops.facsplus.recognize()
    assert sio.scene_state() == before


def test_recognize_neutral_take_finds_no_event(empty_scene, addon, model, physics, clip90):
    import bpy

    sio = scene_io(addon)
    still = np.random.default_rng(1).normal(0, 0.004, (90, 36))
    still[0] = 0
    sio.write_conversion(bpy.context.scene, synthetic_result(model, physics, clip90, first=0,
                                                             last=89, actuations=still))
    assert bpy.ops.facsplus.recognize() == {'FINISHED'}
    assert bpy.context.scene[sio.RECOGNITION_RECORD].to_dict()["events"] == []


def test_cli_blend_reproduces_the_csv_landmarks(empty_scene, addon, clip, model, tmp_path):
    """Issue 6's check end to end: the registered command line writes .blend + .csv; reopening the
    .blend and going to scene frame i + 1 puts the landmark vertices on the CSV's lm_* (0.5 px)."""
    import bpy

    from solver.landmarks import save_landmarks
    from solver.outputs import read_csv

    sio = scene_io(addon)
    save_landmarks(tmp_path / "lm.json", _landmarks_for(clip, model))
    out, csv = tmp_path / "take.blend", tmp_path / "take.csv"
    code = addon.cli.main(["convert", str(clip), "--landmarks", str(tmp_path / "lm.json"),
                           "--out", str(out), "--csv", str(csv), "--quiet"])
    assert code == 0 and out.is_file() and csv.is_file()
    cols = read_csv(csv)
    bpy.context.preferences.filepaths.use_scripts_auto_execute = False
    bpy.ops.wm.open_mainfile(filepath=str(out))
    scene = bpy.context.scene
    face = sio.face_object(scene)
    rows = np.linspace(0, len(cols["frame"]) - 1, 6).round().astype(int)
    for row in rows:
        scene.frame_set(int(cols["frame"][row]) + 1)
        got = sio.evaluated_landmarks_px(scene, face)
        want = np.array([[cols[f"lm_{n}_x"][row], cols[f"lm_{n}_y"][row]] for n in LANDMARK_NAMES])
        assert np.abs(got - want).max() < 0.5, (row, np.abs(got - want).max())


def test_clear_result_returns_to_the_fitted_face(empty_scene, addon, model, physics, clip):
    import bpy
    from mathutils import Euler, Matrix, Vector

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    bpy.ops.facsplus.add_face()
    before = sio.datablock_names()
    result = synthetic_result(model, physics, clip, seed=8)
    sio.write_conversion(bpy.context.scene, result, face=sio.face_object())
    scene = bpy.context.scene
    scene.frame_set(20)
    assert bpy.ops.facsplus.clear_result() == {'FINISHED'}
    bpy.context.view_layer.update()
    assert sio.datablock_names() == before and not list(scene.timeline_markers)
    face = sio.face_object()
    assert face.animation_data.action is None and sio.RESULT_RECORD not in scene
    assert all(face[f"facsplus_act_{a}"] == 0.0 for a in ACTUATOR_IDS)
    p = result.placement
    loc, rot, scl = sio.similarity_to_transform(p.translation[0], p.translation[1], p.scale,
                                                p.roll_deg)
    expected = Matrix.LocRotScale(Vector(loc), Euler(rot), Vector(scl))
    np.testing.assert_allclose(np.array(face.matrix_world), np.array(expected), atol=1e-6)
    assert not bpy.ops.facsplus.clear_result.poll()


def test_analyze_a_video_that_went_missing_changes_nothing(empty_scene, addon, tmp_path):
    import shutil

    import bpy

    sio = scene_io(addon)
    moved = tmp_path / "moved.mp4"
    media.write_clip(moved, media.textured_frames(6, (W, H)))
    bpy.ops.facsplus.import_video(filepath=str(moved))
    shutil.move(moved, tmp_path / "elsewhere.mp4")
    before = sio.scene_state()
    for op in ("analyze", "place_landmarks"):       # the one message, whichever step finds it
        with pytest.raises(RuntimeError, match=f"FACS\\+: no such file: {moved}"):
            getattr(bpy.ops.facsplus, op)()
    assert sio.scene_state() == before


@pytest.mark.slow
def test_calibrated_conversion_reproduces_its_landmarks_from_blend_npz_and_csv(
        empty_scene, addon, tmp_path, monkeypatch):
    """``accurate`` calibrates the face's insertions (``calibrate_insertions``): the command line's
    .blend, its ``--result`` archive and its CSV with the JSON beside it all bake the calibrated
    responses, so the landmark vertices land on the CSV's lm_* (0.5 px).  A CSV alone bakes the
    model's own responses."""
    import json
    import shutil

    import bpy
    import cv2

    from solver import pipeline
    from solver.landmarks import LandmarkSet, save_landmarks
    from solver.outputs import read_csv
    from solver.placement import fit_face
    from solver.roundtrip import ASTRONAUT_LANDMARKS, astronaut_frame, make_clip, perturbed_face

    sio = scene_io(addon)
    ref = astronaut_frame()
    size = (ref.shape[1], ref.shape[0])
    gm, gph = perturbed_face(1.2)
    clip = make_clip("smile", ref, gm, fit_face(gm, ASTRONAUT_LANDMARKS, size), gph, FPS, frames=24,
                     seed=3, workdir=tmp_path)
    video = media.write_clip(tmp_path / "smile.mp4",
                             [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in clip.frames], FPS)
    save_landmarks(tmp_path / "lm.json", LandmarkSet(0, size, dict(ASTRONAUT_LANDMARKS)))
    monkeypatch.setenv("FACSPLUS_QUALITY", "accurate")
    outs = {k: tmp_path / f"take.{k}" for k in ("blend", "csv", "json", "npz")}
    code = addon.cli.main(["convert", str(video), "--landmarks", str(tmp_path / "lm.json"), "--quiet",
                           "--out", str(outs["blend"]), "--csv", str(outs["csv"]),
                           "--json", str(outs["json"]), "--result", str(outs["npz"])])
    assert code == 0
    shift = json.loads(outs["json"].read_text())["parameters"]["insertion_shift"]
    assert max(abs(v) for xy in shift.values() for v in xy) > 0.005, shift
    cols = read_csv(outs["csv"])
    rows = np.linspace(0, len(cols["frame"]) - 1, 5).round().astype(int)

    def check(kind):
        scene = bpy.context.scene
        face = sio.face_object(scene)
        for row in rows:
            scene.frame_set(int(cols["frame"][row]) + 1)
            got = sio.evaluated_landmarks_px(scene, face)
            want = np.array([[cols[f"lm_{n}_x"][row], cols[f"lm_{n}_y"][row]] for n in LANDMARK_NAMES])
            assert np.abs(got - want).max() < 0.5, (kind, row, np.abs(got - want).max())

    bpy.context.preferences.filepaths.use_scripts_auto_execute = False
    bpy.ops.wm.open_mainfile(filepath=str(outs["blend"]))
    check("blend")
    for kind in ("npz", "csv"):
        bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
        bpy.ops.facsplus.import_video(filepath=str(video))
        assert bpy.ops.facsplus.load_result(filepath=str(outs[kind])) == {'FINISHED'}, kind
        check(kind)
    alone = tmp_path / "alone" / "take.csv"
    alone.parent.mkdir()
    shutil.copy(outs["csv"], alone)
    loaded = pipeline.load_result(alone)
    assert loaded.muscle_responses is None and loaded.responses is loaded.physics.U
    with_json = pipeline.load_result(outs["csv"])
    np.testing.assert_allclose(with_json.muscle_responses, pipeline.load_result(outs["npz"]).muscle_responses,
                               atol=1e-4)      # mm (the JSON rounds the shifts to 6 decimals)


# ---------------------------------------------------------------------------------------------
# What an animator has in the scene is not lost or misread
# ---------------------------------------------------------------------------------------------
def test_expression_demo_refuses_to_replace_an_analysis_result(empty_scene, addon, model, physics,
                                                               clip):
    import bpy

    sio = scene_io(addon)
    sio.write_conversion(bpy.context.scene, synthetic_result(model, physics, clip, seed=9))
    bpy.context.view_layer.update()
    before = sio.scene_state()
    with pytest.raises(RuntimeError, match="holds an analysis result; Clear Result first"):
        bpy.ops.facsplus.key_expressions()
    assert sio.scene_state() == before
    assert bpy.ops.facsplus.clear_result() == {'FINISHED'}
    assert bpy.ops.facsplus.key_expressions() == {'FINISHED'}


def test_the_animators_own_action_is_kept_in_the_file(empty_scene, addon, model, physics, clip,
                                                      tmp_path):
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    bpy.ops.facsplus.add_face()
    face = sio.face_object()
    face.keyframe_insert("location", frame=1)
    mine = face.animation_data.action
    mine.name = "my hand keys"
    assert "my hand keys" in analysis_ops(addon).kept_action_note(face)
    sio.write_conversion(bpy.context.scene, synthetic_result(model, physics, clip, seed=10),
                         face=face)
    assert face.animation_data.action.name == sio.RESULT_ACTION
    assert analysis_ops(addon).kept_action_note(face) is None      # FACS+'s own: no note
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "shot.blend"))
    kept = bpy.data.actions.get("my hand keys")
    assert kept is not None and kept.use_fake_user and len(kept.layers[0].strips[0]
                                                          .channelbags[0].fcurves) == 3


def test_a_result_for_another_video_is_refused(empty_scene, addon, model, physics, clip, tmp_path):
    """The result's video is not on this machine: the scene's video must have its size, length and
    rate (the same file moved), else nothing is written."""
    import dataclasses

    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    result = synthetic_result(model, physics, clip, seed=11)
    result.video = dataclasses.replace(result.video, path=str(tmp_path / "elsewhere" / "take.mp4"))
    other = synthetic_result(model, physics, clip, seed=11)
    other.video = dataclasses.replace(result.video, frames=N_FRAMES + 30, fps=30.0)
    before = sio.scene_state()
    with pytest.raises(sio.SceneError, match=f"is for a {W}x{H}, {N_FRAMES + 30}-frame, 30 "):
        sio.write_conversion(bpy.context.scene, other)
    assert sio.scene_state() == before
    sio.write_conversion(bpy.context.scene, result)       # the same video, moved: accepted
    assert sio.RESULT_RECORD in bpy.context.scene


def test_importing_another_video_removes_the_earlier_videos_result(empty_scene, addon, model,
                                                                   physics, clip, tmp_path):
    import bpy

    sio = scene_io(addon)
    scene = bpy.context.scene
    sio.write_conversion(scene, synthetic_result(model, physics, clip, seed=12))
    assert bpy.ops.facsplus.recognize() == {'FINISHED'}
    other = media.write_clip(tmp_path / "other.mp4", media.textured_frames(8, (W, H)), FPS)
    assert bpy.ops.facsplus.import_video(filepath=str(other)) == {'FINISHED'}
    face = sio.face_object(scene)
    assert sio.RESULT_RECORD not in scene and sio.RECOGNITION_RECORD not in scene
    assert not list(scene.timeline_markers) and face.animation_data.action is None
    assert not [a for a in bpy.data.actions if a.get(sio.ROLE) == "result"]
    assert all(face[f"facsplus_act_{a}"] == 0.0 for a in ACTUATOR_IDS)


def test_recognize_times_the_phases_by_the_videos_rate(empty_scene, addon, model, physics, clip90):
    import bpy

    sio = scene_io(addon)
    scene = bpy.context.scene
    sio.write_conversion(scene, synthetic_result(model, physics, clip90, first=0, last=89,
                                                 actuations=smile_actuations()))
    from bpy_extras import anim_utils

    def phases():
        face = sio.face_object(scene)
        cbag = anim_utils.animdata_get_channelbag_for_assigned_slot(face.animation_data)
        fits = {fc.data_path: [tuple(k.co) for k in fc.keyframe_points] for fc in cbag.fcurves
                if fc.data_path.startswith('["facsplus_fit_')}
        return sorted((m.name, m.frame) for m in scene.timeline_markers), fits

    assert bpy.ops.facsplus.recognize() == {'FINISHED'}
    before = phases()
    assert before[0] and before[1]
    scene.render.fps, scene.render.fps_base = 60, 1.0      # the animator retimes the scene
    assert bpy.ops.facsplus.recognize() == {'FINISHED'}
    assert phases() == before
