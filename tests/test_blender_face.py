"""Add FACS+ Face, Place, Fit and landmark JSON in bpy (generated clips), with bad landmarks."""
from __future__ import annotations

import importlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import media
from solver.actuators import ACTUATOR_IDS, LANDMARK_NAMES, REGION_NAMES

W, H, N = 320, 240, 10


def scene_io(addon):
    return importlib.import_module(addon.__name__ + ".facsplus_addon.scene")


@pytest.fixture(scope="module")
def model():
    from solver.facemodel import generic_face

    return generic_face()


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    d = tmp_path_factory.mktemp("blender_face")
    media.write_clip(d / "astronaut.mp4", media.textured_frames(N, (W, H)))
    rng = np.random.default_rng(0)
    blank = [cv2.GaussianBlur(rng.integers(90, 160, (H, W, 3), dtype=np.uint8), (0, 0), 3)
             for _ in range(N)]
    media.write_clip(d / "noface.mp4", blank)
    return d


def local_co(mesh_data) -> np.ndarray:
    co = np.empty(len(mesh_data) * 3, np.float32)
    mesh_data.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def files_state(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# ---------------------------------------------------------------------------------------------
# Add FACS+ Face
# ---------------------------------------------------------------------------------------------
def test_add_face_mesh_axes_groups_and_muscles(empty_scene, addon, model):
    import bpy

    sio = scene_io(addon)
    assert bpy.ops.facsplus.add_face() == {'FINISHED'}
    face = sio.face_object()
    me = face.data
    n = len(model.vertices)
    assert len(me.vertices) == n and len(me.polygons) == len(model.triangles)
    # DESIGN.md axes: X = x, Y = -z, Z = y, millimetres -> metres (true-size face)
    co = local_co(me.vertices)
    v = model.vertices
    np.testing.assert_allclose(co, np.c_[v[:, 0], -v[:, 2], v[:, 1]] * 1e-3, atol=1e-7)
    lm = sio.landmark_indices(face)
    assert lm == {k: int(i) for k, i in model.landmarks.items() if k in LANDMARK_NAMES}
    assert co[lm["eye_outer_l"], 0] > 0 > co[lm["eye_outer_r"], 0]        # subject's left = +X
    assert co[lm["nose_tip"], 1] == co[:, 1].min()                        # nearest the camera (-Y)
    assert co[lm["chin"], 2] < co[lm["lip_lower_mid"], 2] < co[lm["nose_tip"], 2]
    normals = np.empty(len(me.polygons) * 3, np.float32)
    me.polygons.foreach_get("normal", normals)
    assert (normals.reshape(-1, 3)[:, 1] < 0).mean() > 0.95, "faces must look toward the camera"

    # vertex groups: the 80 regions exactly, FIXED, one LM_<name> per landmark
    members: dict[str, set] = {g.name: set() for g in face.vertex_groups}
    for vert in me.vertices:
        for ge in vert.groups:
            members[face.vertex_groups[ge.group].name].add(vert.index)
    for r, name in enumerate(REGION_NAMES):
        assert members[name] == set(np.flatnonzero(model.vertex_region == r).tolist()), name
    assert members["FIXED"] == set(np.flatnonzero(model.fixed).tolist())
    for name in LANDMARK_NAMES:
        assert members[f"LM_{name}"] == {lm[name]}
    # the 36 actuation properties, at rest
    assert [k for k in face.keys() if k.startswith(sio.ACT_PREFIX)] == \
        [sio.ACT_PREFIX + a for a in ACTUATOR_IDS]
    assert all(face[sio.ACT_PREFIX + a] == 0.0 for a in ACTUATOR_IDS)
    # muscles: one spline per muscle in the face's local frame, parented (moves with the face)
    muscles = sio.muscle_object(face)
    assert muscles is not None and muscles.parent == face and muscles.type == 'CURVE'
    splines = muscles.data.splines
    assert len(splines) == len(model.muscles) == 36
    for sp, m in zip(splines, model.muscles):
        pts = np.array([p.co[:3] for p in sp.points])
        np.testing.assert_allclose(pts, sio.model_to_local(m.path), atol=1e-7)
    assert face.get("facsplus_model_hash") == model.hash()


def test_second_face_is_refused_and_scene_unchanged(empty_scene, addon):
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.add_face()
    before = sio.scene_state()
    with pytest.raises(RuntimeError, match="already has a FACS\\+ face"):
        bpy.ops.facsplus.add_face()
    assert sio.scene_state() == before


def test_model_maps_are_inverse_and_placement_transform_matches_project(addon, model):
    sio = scene_io(addon)
    v = model.vertices
    np.testing.assert_allclose(sio.local_to_model(sio.model_to_local(v)), v, atol=1e-12)
    # the object transform of a similarity reproduces Placement.project's formula
    from mathutils import Euler, Matrix, Vector

    t, s, roll = np.array([151.0, 97.5]), 1.7, 12.5
    loc, rot, scl = sio.similarity_to_transform(t[0], t[1], s, roll)
    M = Matrix.LocRotScale(Vector(loc), Euler(rot), Vector(scl))
    th = np.radians(roll)
    R = np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    expected = t + s * (np.c_[v[:, 0], -v[:, 1]] @ R.T)
    world = np.array([M @ Vector(p) for p in sio.model_to_local(v)])
    np.testing.assert_allclose(sio.world_to_pixel(world), expected, atol=1e-4)  # mathutils: float32


# ---------------------------------------------------------------------------------------------
# Place, Fit, landmark JSON
# ---------------------------------------------------------------------------------------------
def _imported(clips, name="astronaut.mp4", frame=3):
    import bpy

    bpy.ops.facsplus.import_video(filepath=str(clips / name))
    bpy.context.scene.frame_set(frame + 1)


def _empties(sio):
    import bpy

    data = sio.read_landmark_empties(bpy.context.scene)
    return data["frame"], {k: tuple(v) for k, v in data["points"].items()}


def test_place_uses_the_detector_on_the_current_frame(empty_scene, addon, clips):
    import bpy

    from solver.placement import NoFaceError, detect_landmarks
    from solver.video import read_frames, to_gray

    sio = scene_io(addon)
    _imported(clips, frame=3)
    assert bpy.ops.facsplus.place_landmarks() == {'FINISHED'}
    frame, points = _empties(sio)
    assert frame == 3 and set(points) == set(LANDMARK_NAMES)
    gray = to_gray(next(read_frames(clips / "astronaut.mp4", 3, 3))[2])
    try:
        expected = detect_landmarks(gray)
    except NoFaceError:
        pytest.skip("the detector finds no face on the generated astronaut frame")
    for name in LANDMARK_NAMES:
        x, y = expected[name]
        exp = (min(max(x, 0), W - 1), min(max(y, 0), H - 1))
        np.testing.assert_allclose(points[name], exp, atol=1e-3)
    # the empties lie in the image plane in front of the face and only move in it
    coll = sio.landmark_collection(bpy.context.scene)
    assert len(coll.objects) == 14
    assert all(o.location.y == pytest.approx(sio.LANDMARK_Y) and o.lock_location[1]
               for o in coll.objects)


def test_place_without_a_face_starts_from_the_generic_layout(empty_scene, addon, clips, model):
    import bpy

    sio = scene_io(addon)
    _imported(clips, "noface.mp4", frame=0)
    assert bpy.ops.facsplus.place_landmarks() == {'FINISHED'}
    _, points = _empties(sio)
    default = sio.default_landmarks(model, (W, H))
    for name in LANDMARK_NAMES:
        np.testing.assert_allclose(points[name], default[name], atol=1e-3)
    # sides as a viewer sees them: the subject's left eye is on the image's right
    assert points["eye_outer_l"][0] > points["eye_outer_r"][0]
    assert points["chin"][1] > points["nose_tip"][1] > points["brow_inner_l"][1]


def _fitted(sio, model):
    from solver.placement import fit_face

    frame, points = _empties(sio)
    return fit_face(model, points, (W, H), frame=frame)


def test_fit_projects_landmark_vertices_onto_the_empties(empty_scene, addon, clips, model):
    import bpy

    sio = scene_io(addon)
    _imported(clips, "noface.mp4")
    bpy.ops.facsplus.place_landmarks()
    # the user drags two landmarks (a smile to the right, the chin down)
    coll = sio.landmark_collection(bpy.context.scene)
    for ob in coll.objects:
        if ob["facsplus_landmark"] == "mouth_corner_l":
            ob.location.x += 4 * sio.PX
            ob.location.z += 2 * sio.PX
        if ob["facsplus_landmark"] == "chin":
            ob.location.z -= 5 * sio.PX
    assert bpy.ops.facsplus.fit_face() == {'FINISHED'}
    face = sio.face_object()
    placement = _fitted(sio, model)
    np.testing.assert_allclose(local_co(face.data.vertices),
                               sio.model_to_local(placement.vertices), atol=1e-7)
    bpy.context.view_layer.update()
    got = sio.evaluated_landmarks_px(bpy.context.scene, face)
    idx = [model.landmarks[n] for n in LANDMARK_NAMES]
    np.testing.assert_allclose(got, placement.project(placement.vertices[idx]), atol=0.01)
    _, points = _empties(sio)
    target = np.array([points[n] for n in LANDMARK_NAMES])
    assert np.abs(got - target).max() < 1.0   # placement's own guarantee: within 1 px
    assert face["facsplus_placement"]["frame"] == 3


def test_fit_keeps_shape_key_offsets(empty_scene, addon, clips, model):
    """A re-fit moves the basis; every shape key keeps its offset from it."""
    import bpy

    sio = scene_io(addon)
    _imported(clips, "noface.mp4")
    bpy.ops.facsplus.place_landmarks()
    bpy.ops.facsplus.fit_face()
    face = sio.face_object()
    face.shape_key_add(name="Basis", from_mix=False)
    kb = face.shape_key_add(name="probe", from_mix=False)
    offset = np.random.default_rng(1).normal(0, 1e-3, (len(face.data.vertices), 3))
    kb.data.foreach_set("co", (local_co(kb.data) + offset).astype(np.float32).ravel())
    for ob in sio.landmark_collection(bpy.context.scene).objects:
        ob.location.x += 3 * sio.PX
    bpy.ops.facsplus.fit_face()
    key = face.data.shape_keys
    np.testing.assert_allclose(local_co(key.key_blocks["probe"].data)
                               - local_co(key.reference_key.data), offset, atol=2e-7)


def test_landmark_json_round_trip(empty_scene, addon, clips, tmp_path):
    import bpy

    from solver.landmarks import load_landmarks

    sio = scene_io(addon)
    _imported(clips, "noface.mp4", frame=2)
    bpy.ops.facsplus.place_landmarks()
    frame, points = _empties(sio)
    path = tmp_path / "lm.json"
    assert bpy.ops.facsplus.export_landmarks(filepath=str(path)) == {'FINISHED'}
    saved = load_landmarks(path, (W, H))
    assert saved.frame == 2 and saved.image_size == (W, H)
    for n in LANDMARK_NAMES:
        np.testing.assert_allclose(saved.points[n], points[n], atol=1e-6)
    # move everything, go elsewhere, import: the empties and the frame come back
    for ob in sio.landmark_collection(bpy.context.scene).objects:
        ob.location.x += 10 * sio.PX
    bpy.context.scene.frame_set(7)
    assert bpy.ops.facsplus.import_landmarks(filepath=str(path)) == {'FINISHED'}
    assert bpy.context.scene.frame_current == 3
    frame2, points2 = _empties(sio)
    assert frame2 == 2
    for n in LANDMARK_NAMES:
        np.testing.assert_allclose(points2[n], points[n], atol=1e-3)


# ---------------------------------------------------------------------------------------------
# Bad landmarks: one line, nothing changed (scene and files)
# ---------------------------------------------------------------------------------------------
def _good_json(sio, model) -> dict:
    pts = sio.default_landmarks(model, (W, H))
    return {"frame": 1, "image_size": [W, H], "points": {n: list(p) for n, p in pts.items()}}


def _bad_files(folder: Path, good: dict) -> dict[str, str]:
    partial = json.loads(json.dumps(good))
    del partial["points"]["mouth_corner_r"]
    outside = json.loads(json.dumps(good))
    outside["points"]["chin"] = [150.0, H + 30.0]
    mismatch = json.loads(json.dumps(good))
    mismatch["image_size"] = [640, 480]
    nan = json.loads(json.dumps(good))
    nan["points"]["nose_tip"] = ["a", 3]
    late = json.loads(json.dumps(good))
    late["frame"] = N + 5
    cases = {"partial.json": (partial, "missing landmark mouth_corner_r"),
             "outside.json": (outside, "landmark chin"),
             "mismatch.json": (mismatch, "does not match the video"),
             "wrong_type.json": (nan, "landmark nose_tip x is not a number"),
             "late.json": (late, "past the video's last frame")}
    out = {}
    for name, (data, msg) in cases.items():
        (folder / name).write_text(json.dumps(data))
        out[name] = msg
    (folder / "malformed.json").write_text('{"frame": 0, "image_size": [320, 240], "points": {')
    out["malformed.json"] = "not valid JSON"
    out["missing.json"] = "no such landmarks file"
    return out


@pytest.mark.parametrize("case", ["partial.json", "outside.json", "mismatch.json",
                                  "wrong_type.json", "late.json", "malformed.json", "missing.json"])
def test_bad_landmark_file_changes_nothing(empty_scene, addon, clips, model, tmp_path, case):
    import bpy

    sio = scene_io(addon)
    _imported(clips, "noface.mp4")
    bpy.ops.facsplus.place_landmarks()
    messages = _bad_files(tmp_path, _good_json(sio, model))
    bpy.ops.ed.undo_push(message="before import")
    before, files = sio.scene_state(), files_state(tmp_path)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.facsplus.import_landmarks(filepath=str(tmp_path / case))
    text = str(err.value).strip()
    assert messages[case] in text and "\n" not in text, text
    assert sio.scene_state() == before and files_state(tmp_path) == files


def _drop(sio, name):
    import bpy

    for ob in sio.landmark_collection(bpy.context.scene).objects:
        if ob["facsplus_landmark"] == name:
            bpy.data.objects.remove(ob)
            return


def _drag_out(sio, name):
    import bpy

    for ob in sio.landmark_collection(bpy.context.scene).objects:
        if ob["facsplus_landmark"] == name:
            ob.location.x = -25 * sio.PX


@pytest.mark.parametrize("edit, message", [
    ("delete", "missing landmark brow_outer_r"),
    ("outside", "landmark eye_inner_l (-25, "),
])
@pytest.mark.parametrize("op", ["fit_face", "export_landmarks"])
def test_bad_placed_landmarks_change_nothing(empty_scene, addon, clips, tmp_path, edit, message, op):
    import bpy

    sio = scene_io(addon)
    _imported(clips, "noface.mp4")
    bpy.ops.facsplus.place_landmarks()
    bpy.ops.facsplus.add_face()
    if edit == "delete":
        _drop(sio, "brow_outer_r")
    else:
        _drag_out(sio, "eye_inner_l")
    bpy.ops.ed.undo_push(message="before")
    before, files = sio.scene_state(), files_state(tmp_path)
    kwargs = {"filepath": str(tmp_path / "out.json")} if op == "export_landmarks" else {}
    with pytest.raises(RuntimeError) as err:
        getattr(bpy.ops.facsplus, op)(**kwargs)
    assert message in str(err.value)
    assert sio.scene_state() == before
    assert files_state(tmp_path) == files, "a failed export must not leave a file"


@pytest.mark.parametrize("op", ["place_landmarks", "fit_face", "export_landmarks",
                                "import_landmarks"])
def test_face_steps_need_a_video(empty_scene, addon, tmp_path, op):
    import bpy

    sio = scene_io(addon)
    before = sio.scene_state()
    kwargs = {"filepath": str(tmp_path / "x.json")} if "landmarks" in op and op != "place_landmarks" else {}
    with pytest.raises(RuntimeError, match="import a video first"):
        getattr(bpy.ops.facsplus, op)(**kwargs)
    assert sio.scene_state() == before


def test_degenerate_landmarks_are_refused_by_fit(empty_scene, addon, clips):
    """All 14 landmarks dragged onto one spot: fit_face's ValueError is one report line."""
    import bpy

    sio = scene_io(addon)
    _imported(clips, "noface.mp4")
    bpy.ops.facsplus.place_landmarks()
    for ob in sio.landmark_collection(bpy.context.scene).objects:
        ob.location.x, ob.location.z = 100 * sio.PX, -80 * sio.PX
    bpy.ops.ed.undo_push(message="before")
    before = sio.scene_state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.facsplus.fit_face()
    text = str(err.value).strip()
    assert text.startswith("Error: FACS+: ") and "\n" not in text and "internal" not in text, text
    assert sio.scene_state() == before


def test_deleting_the_face_leaves_no_second_set_of_muscle_lines(empty_scene, addon):
    """The muscle lines cannot be selected (clicks go to the face), so deleting the face leaves
    them behind; the next face removes them."""
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.add_face()
    bpy.ops.object.select_all(action='SELECT')
    bpy.ops.object.delete()
    assert [o.name for o in sio.tagged("muscles")] == [sio.MUSCLES_NAME]   # left behind
    assert bpy.ops.facsplus.add_face() == {'FINISHED'}
    lines = sio.tagged("muscles")
    assert len(lines) == 1 and lines[0].parent == sio.face_object()
    assert lines[0].name == sio.MUSCLES_NAME and len(bpy.data.curves) == 1


def test_landmarks_placed_on_another_video_are_refused(empty_scene, addon, clips, tmp_path):
    import bpy

    sio = scene_io(addon)
    _imported(clips)
    bpy.ops.facsplus.place_landmarks()
    small = media.write_clip(tmp_path / "small.mp4", media.textured_frames(N, (160, 120)))
    bpy.ops.facsplus.import_video(filepath=str(small))
    before = sio.scene_state()
    for op, kwargs in (("fit_face", {}), ("export_landmarks", {"filepath": str(tmp_path / "l.json")}),
                       ("analyze", {})):
        with pytest.raises(RuntimeError, match=f"placed on a {W}x{H} video, this one is 160x120: "
                                               "Place Landmarks again"):
            getattr(bpy.ops.facsplus, op)(**kwargs)
    assert sio.scene_state() == before and not (tmp_path / "l.json").exists()
    assert bpy.ops.facsplus.place_landmarks() == {'FINISHED'}
    assert bpy.ops.facsplus.fit_face() == {'FINISHED'}
