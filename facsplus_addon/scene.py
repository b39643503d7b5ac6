# SPDX-License-Identifier: GPL-3.0-or-later
"""Writes FACS+ data into a Blender scene and reads it back (main thread only).

Everything the operators, the command line's ``.blend`` and the scripts put into Blender goes
through this module, so the conventions below hold everywhere.  It depends on nothing registered
(no ``Scene.facsplus`` property group): the shell's ``facsplus convert`` imports it without the
extension being enabled, so all state lives in plain ID properties (``facsplus_role`` tags).

Coordinates
-----------
*Image plane.*  A pixel ``(x, y)`` in DESIGN.md's convention ((0, 0) is the centre of the top-left
pixel, x right, y down) is the world point::

    X = PX * x,    Z = -PX * y,    (any Y: the camera is orthographic)      PX = 0.001

i.e. **one pixel is one millimetre of world space** and the image's top-left pixel centre sits at the
world origin.  The camera ``FACS+ Camera`` is orthographic, looks along +Y from ``Y = -CAMERA_Y``,
is centred on the image (``X = PX (W-1)/2``, ``Z = -PX (H-1)/2``) with ``ortho_scale = PX max(W, H)``
and the render resolution is the video's ``W x H``, so Blender's normalised view coordinates (u, v)
give back ``x = u W - 0.5``, ``y = (1 - v) H - 0.5`` exactly (DESIGN.md).

*Face mesh.*  The model frame (millimetres, +x subject's left, +y up, +z toward the camera) maps to
the face object's local space in metres with DESIGN.md's axes: ``X = MM x, Y = -MM z, Z = MM y``
(``MM = 0.001``), so the mesh is the true-size face and shape-key offsets are ``MM * U`` columns.

*Placement and pose.*  ``Placement.project(v) = t + s R_img(roll) [v_x, -v_y]`` becomes the object
transform ``location = (PX t_x, 0, -PX t_y)``, ``rotation_euler = (0, -roll, 0)`` (a rotation about
+Y by -roll is counter-clockwise as the camera sees it) and uniform ``scale = s`` (px per mm; since
PX = MM this is also world millimetres per model millimetre).  The per-frame pose (tx, ty, k, rho)
about the fixed-node centroid c composes into the same form (team brief, "Pose, projection"):
``t' = c + (tx, ty) + k R(rho) (t - c)``, ``s' = k s``, ``roll' = roll + rho``.

Frames: video frame i (0-based, OpenCV's decoding order) is scene frame i + 1 (DESIGN.md).
"""
from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass

import bpy
import numpy as np

from ..solver.actuators import (ACTUATION_RANGE, ACTUATOR_IDS, ACTUATORS, EXPRESSION_NAMES,
                                LANDMARK_NAMES, REGION_NAMES, expression_actuations)

PX = 0.001          # world metres per image pixel
MM = 0.001          # metres per model millimetre (the face mesh is true-size)
CAMERA_Y = 5.0      # the camera sits at Y = -CAMERA_Y, looking along +Y
LANDMARK_Y = -2.0   # landmark empties sit in front of the face (nearer the camera)
FRAME_OFFSET = 1    # scene frame = video frame + 1

ROLE = "facsplus_role"
ACT_PREFIX = "facsplus_act_"
KEY_PREFIX = "muscle."
MODE_PREFIX = "mode."
FACE_NAME = "FACS+ Face"
CAMERA_NAME = "FACS+ Camera"
MUSCLES_NAME = "FACS+ Muscles"
LANDMARKS_NAME = "FACS+ Landmarks"
RESULT_ACTION = "FACS+ Result"
DEMO_ACTION = "FACS+ Expressions"
VIDEO_STRIP = "FACS+ Video"
SOUND_STRIP = "FACS+ Audio"
VIDEO_RECORD = "facsplus_video"      # scene ID property: the imported video's path, size, fps, frames
RESULT_RECORD = "facsplus_result"    # scene ID property: summary of the applied conversion

# The datablock collections FACS+ may create (used for tagging, clean replacement and rollback).
_COLLECTIONS = ("objects", "meshes", "curves", "cameras", "movieclips", "sounds", "actions",
                "materials", "collections", "images")


class SceneError(ValueError):
    """A FACS+ step cannot run on this scene (e.g. no video imported yet); one line for the user."""


# --------------------------------------------------------------------------------------------
# Coordinate maps (pure numpy; see the module docstring)
# --------------------------------------------------------------------------------------------
def model_to_local(vertices_mm: np.ndarray) -> np.ndarray:
    """(n, 3) model-frame millimetres -> (n, 3) face-object local metres (X = x, Y = -z, Z = y)."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    return np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1) * MM


def local_to_model(co_local: np.ndarray) -> np.ndarray:
    """Inverse of :func:`model_to_local`."""
    c = np.asarray(co_local, dtype=np.float64) / MM
    return np.stack([c[:, 0], c[:, 2], -c[:, 1]], axis=1)


def dofs_to_local(column: np.ndarray) -> np.ndarray:
    """A (3n,) node-major DOF vector [x0, y0, z0, x1, ...] in mm -> (n, 3) local metres."""
    return model_to_local(np.asarray(column, dtype=np.float64).reshape(-1, 3))


def pixel_to_world(xy, depth: float = 0.0) -> np.ndarray:
    """DESIGN.md pixels (..., 2) -> world points (..., 3) on the plane Y = ``depth``."""
    xy = np.asarray(xy, dtype=np.float64)
    out = np.empty(xy.shape[:-1] + (3,))
    out[..., 0] = PX * xy[..., 0]
    out[..., 1] = depth
    out[..., 2] = -PX * xy[..., 1]
    return out


def world_to_pixel(co) -> np.ndarray:
    """World points (..., 3) -> DESIGN.md pixels (..., 2) (orthographic: Y is ignored)."""
    co = np.asarray(co, dtype=np.float64)
    return np.stack([co[..., 0] / PX, -co[..., 2] / PX], axis=-1)


def _r_img(theta_rad):
    """R_img(theta) of the team brief: counter-clockwise on screen with image y down."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return np.array([[c, s], [-s, c]]) if np.ndim(theta_rad) == 0 else \
        np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)


def similarity_to_transform(tx, ty, scale, roll_deg):
    """Image similarity ``p = t + scale R_img(roll) [x, -y]`` -> object (location, euler, scale).

    Vectorised: scalars give 3-tuples' arrays of shape (3,), arrays of length T give (T, 3).
    """
    tx, ty, scale, roll = (np.asarray(a, dtype=np.float64) for a in (tx, ty, scale, roll_deg))
    zeros = np.zeros_like(tx)
    location = np.stack([PX * tx, zeros, -PX * ty], axis=-1)
    rotation = np.stack([zeros, -np.radians(roll), zeros], axis=-1)
    scl = np.stack([scale, scale, scale], axis=-1)
    return location, rotation, scl


def fixed_centroid_px(placement, model) -> np.ndarray:
    """``c`` of the pose contract: centroid of the fixed nodes' projections at placement (px)."""
    return placement.project(placement.vertices[np.asarray(model.fixed, dtype=bool)]).mean(axis=0)


def compose_pose(placement, model, pose: np.ndarray):
    """Per-frame similarity (t', s', roll') of ``pose_i ∘ placement`` (team brief contract).

    ``pose`` (T, 4) = [tx, ty, k, rho_deg]; returns t' (T, 2) px, s' (T,), roll' (T,) degrees with
    ``p_frame = c + T + k R(rho) (p_placement - c)`` and ``p_placement = t + s R(roll) [x, -y]``.
    """
    pose = np.atleast_2d(np.asarray(pose, dtype=np.float64))
    c = fixed_centroid_px(placement, model)
    t = np.asarray(placement.translation, dtype=np.float64)
    R = _r_img(np.radians(pose[:, 3]))                      # (T, 2, 2)
    t_new = c + pose[:, :2] + pose[:, 2:3] * np.einsum("tij,j->ti", R, t - c)
    return t_new, pose[:, 2] * float(placement.scale), pose[:, 3] + float(placement.roll_deg)


# --------------------------------------------------------------------------------------------
# Tags, look-ups, rollback
# --------------------------------------------------------------------------------------------
def _tag(idblock, role: str):
    idblock[ROLE] = role
    return idblock


def tagged(role: str, collection: str = "objects") -> list:
    """All datablocks of ``bpy.data.<collection>`` tagged ``facsplus_role == role``."""
    return [d for d in getattr(bpy.data, collection) if d.get(ROLE) == role]


def face_object(scene=None):
    """The scene's FACS+ face (the active object if it is one, else the first tagged face)."""
    scene = scene or bpy.context.scene
    active = getattr(bpy.context, "active_object", None)
    if active is not None and active.get(ROLE) == "face" and scene.objects.get(active.name) == active:
        return active
    for ob in scene.objects:
        if ob.get(ROLE) == "face":
            return ob
    return None


def camera_object(scene=None):
    scene = scene or bpy.context.scene
    for ob in scene.objects:
        if ob.get(ROLE) == "camera":
            return ob
    return None


def video_record(scene=None) -> dict | None:
    """The imported video's ``{path, width, height, fps, frames}`` or None.

    The recorded path is absolute; when that file is gone but the scene's clip resolves (a
    project folder moved with its .blend, which stores the clip's path relative to itself),
    ``path`` is the clip's file instead.
    """
    scene = scene or bpy.context.scene
    rec = scene.get(VIDEO_RECORD)
    if rec is None:
        return None
    rec = rec.to_dict()
    if not os.path.isfile(rec["path"]):
        for clip in scene_clips(scene):
            moved = os.path.abspath(bpy.path.abspath(clip.filepath, library=clip.library))
            if os.path.isfile(moved):
                rec["path"] = moved
                break
    return rec


def require_video(scene=None) -> dict:
    """The video record, after checking that the clip and strip still start on scene frame 1."""
    scene = scene or bpy.context.scene
    rec = video_record(scene)
    if rec is None:
        raise SceneError("import a video first (FACS+ > Video > Import Video)")
    moved = [f"the video strip starts on scene frame {s.frame_start:g}" for s in _video_strips(scene)
             if s.get(ROLE) == "video" and s.frame_start != FRAME_OFFSET]
    moved += [f"the movie clip starts on scene frame {c.frame_start}" for c in scene_clips(scene)
              if c.frame_start != FRAME_OFFSET]
    if moved:
        raise SceneError(f"{moved[0]}: FACS+ keys video frame i on scene frame i + {FRAME_OFFSET}, "
                         f"so move it back to frame {FRAME_OFFSET}")
    return rec


def require_face(scene=None):
    ob = face_object(scene)
    if ob is None:
        raise SceneError("add the FACS+ face first (FACS+ > Face > Add FACS+ Face)")
    return ob


def datablock_names() -> dict[str, frozenset]:
    """Name sets of every datablock collection FACS+ writes to (for rollback and tests)."""
    return {c: frozenset(d.name for d in getattr(bpy.data, c)) for c in _COLLECTIONS}


def _remove_id(idblock) -> None:
    coll = {bpy.types.Object: bpy.data.objects, bpy.types.Mesh: bpy.data.meshes,
            bpy.types.Camera: bpy.data.cameras, bpy.types.MovieClip: bpy.data.movieclips,
            bpy.types.Sound: bpy.data.sounds, bpy.types.Action: bpy.data.actions,
            bpy.types.Material: bpy.data.materials, bpy.types.Collection: bpy.data.collections,
            bpy.types.Image: bpy.data.images}
    for cls, c in coll.items():
        if isinstance(idblock, cls):
            c.remove(idblock)
            return
    if isinstance(idblock, bpy.types.Curve):
        bpy.data.curves.remove(idblock)
        return
    raise TypeError(f"cannot remove {idblock!r}")


_SCENE_SETTINGS = (("frame_start",), ("frame_end",), ("frame_current",), ("render", "fps"),
                   ("render", "fps_base"), ("render", "resolution_x"), ("render", "resolution_y"),
                   ("render", "resolution_percentage"), ("render", "use_sequencer"), ("camera",),
                   ("active_clip",))


def _get_path(obj, path):
    for p in path:
        obj = getattr(obj, p)
    return obj


def _set_path(obj, path, value):
    for p in path[:-1]:
        obj = getattr(obj, p)
    setattr(obj, path[-1], value)


@contextlib.contextmanager
def all_or_nothing(scene=None):
    """On an exception: remove every datablock, strip and marker the block created and restore
    the scene settings (rate, range, size, camera, clip) and FACS+ records, then re-raise.

    Operators and :func:`write_conversion` validate all input before writing, so this is the
    second line of defence against a half-built scene; edits to datablocks that existed before
    (e.g. a re-fitted mesh) are Blender's undo's job (every operator is one undo step).
    """
    scene = scene or bpy.context.scene
    before = datablock_names()
    settings = [(p, _get_path(scene, p)) for p in _SCENE_SETTINGS]
    record_keys = (VIDEO_RECORD, RESULT_RECORD, RECOGNITION_RECORD)
    records = {k: (scene[k].to_dict() if hasattr(scene[k], "to_dict") else scene[k])
               for k in record_keys if k in scene}
    strips = (frozenset(s.name for s in scene.sequence_editor.strips_all)
              if scene.sequence_editor else None)
    had_editor = scene.sequence_editor is not None
    markers = [(m.name, m.frame) for m in scene.timeline_markers]
    try:
        yield
    except BaseException:
        scene.timeline_markers.clear()
        for name, frame in markers:
            scene.timeline_markers.new(name, frame=frame)
        if scene.sequence_editor is not None:
            se = scene.sequence_editor
            for s in list(se.strips_all):
                if strips is None or s.name not in strips:
                    se.strips.remove(s)
            if not had_editor:
                scene.sequence_editor_clear()
        after = datablock_names()
        for c in ("objects", "actions", "cameras", "curves", "meshes", "materials", "movieclips",
                  "sounds", "collections", "images"):
            for name in after[c] - before[c]:
                d = getattr(bpy.data, c).get(name)
                if d is not None:
                    _remove_id(d)
        for p, v in settings:
            with contextlib.suppress(Exception):
                _set_path(scene, p, v)
        for k in record_keys:
            if k in records:
                scene[k] = records[k]
            elif k in scene:
                del scene[k]
        raise


# --------------------------------------------------------------------------------------------
# Video: movie clip, movie + sound strips, orthographic camera, fps and frame range
# --------------------------------------------------------------------------------------------
def has_audio(path: str) -> bool:
    """True when Blender's audio library can read a sound stream from ``path``."""
    try:
        import aud
    except ImportError:  # pragma: no cover - aud ships with every Blender build
        return False
    try:
        return aud.Sound(path).length > 0
    except Exception:  # aud.error: "couldn't be read with any installed file reader"
        return False


def set_scene_video_settings(scene, width: int, height: int, fps: float, frames: int) -> None:
    """Render size = video size, scene rate = video rate (fps/fps_base), frames 1..N (DESIGN.md)."""
    scene.render.resolution_x, scene.render.resolution_y = int(width), int(height)
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    # fps/fps_base represents fractional rates exactly enough (29.97 -> 30 / 1.001).
    scene.render.fps = max(1, int(round(fps)))
    scene.render.fps_base = scene.render.fps / float(fps)
    scene.frame_start = FRAME_OFFSET
    scene.frame_end = FRAME_OFFSET + max(int(frames), 1) - 1
    scene.frame_current = FRAME_OFFSET


def ensure_camera(scene, width: int, height: int, clip=None):
    """The orthographic camera that frames the ``width x height`` image exactly (module docstring)."""
    cam = camera_object(scene)
    if cam is None:
        data = _tag(bpy.data.cameras.new(CAMERA_NAME), "camera")
        cam = _tag(bpy.data.objects.new(CAMERA_NAME, data), "camera")
        scene.collection.objects.link(cam)
    data = cam.data
    data.type = 'ORTHO'
    data.ortho_scale = PX * max(width, height)
    data.sensor_fit = 'AUTO'
    data.shift_x = data.shift_y = 0.0
    data.clip_start, data.clip_end = 0.01, 2.0 * CAMERA_Y
    data.passepartout_alpha = 0.8
    cam.location = (PX * (width - 1) / 2.0, -CAMERA_Y, -PX * (height - 1) / 2.0)
    cam.rotation_mode = 'XYZ'
    cam.rotation_euler = (math.pi / 2.0, 0.0, 0.0)     # looks along +Y, up = +Z
    cam.scale = (1.0, 1.0, 1.0)
    scene.camera = cam
    data.background_images.clear()
    if clip is not None:
        data.show_background_images = True
        bg = data.background_images.new()
        bg.source = 'MOVIE_CLIP'
        bg.clip = clip
        bg.use_camera_clip = False
        bg.alpha = 1.0
        bg.display_depth = 'BACK'
        bg.frame_method = 'FIT'
        bg.clip_user.proxy_render_size = 'FULL'
    return cam


def _remove_strips(scene, strips) -> None:
    se = scene.sequence_editor
    for s in strips:
        sound = getattr(s, "sound", None)
        se.strips.remove(s)
        if sound is not None and sound.users == 0:
            bpy.data.sounds.remove(sound)


def _video_strips(scene) -> list:
    se = scene.sequence_editor
    return [s for s in se.strips_all if s.get(ROLE) in ("video", "audio")] if se else []


def scene_clips(scene) -> list:
    """The FACS+ movie clips ``scene`` shows: its active clip and its camera's background."""
    cam = camera_object(scene)
    shown = [scene.active_clip] + ([bg.clip for bg in cam.data.background_images]
                                   if cam is not None and cam.type == 'CAMERA' else [])
    out = []
    for clip in shown:
        if clip is not None and clip.get(ROLE) == "clip" and clip not in out:
            out.append(clip)
    return out


def _remove_scene_clips(scene, clips) -> None:
    """Remove ``clips`` from ``scene``, and from the file unless another scene shows them."""
    others = [s for s in bpy.data.scenes if s != scene]
    for clip in clips:
        if scene.active_clip == clip:
            scene.active_clip = None
        if not any(clip in scene_clips(s) for s in others):
            bpy.data.movieclips.remove(clip)


def remove_video(scene) -> None:
    """Remove the FACS+ clip, strips, sound and camera of ``scene`` (other scenes keep theirs)."""
    clips = scene_clips(scene)
    _remove_strips(scene, _video_strips(scene))
    cam = camera_object(scene)
    if cam is not None:
        data = cam.data
        bpy.data.objects.remove(cam)
        if data is not None and data.users == 0:
            bpy.data.cameras.remove(data)
    _remove_scene_clips(scene, clips)
    if VIDEO_RECORD in scene:
        del scene[VIDEO_RECORD]


@dataclass
class VideoSetup:
    clip: object
    camera: object
    movie_strip: object
    sound_strip: object | None
    info: object
    cleared_result: bool = False     # the scene's result was of the earlier video


def import_video(scene, path: str, info=None) -> VideoSetup:
    """Clip + movie strip (+ sound strip) + camera + scene rate/range/size for ``path``.

    ``solver.video.probe_video`` decides readability first (Blender loads garbage files as 0-frame
    clips without complaint), so a bad file raises ``VideoError`` before anything is touched.
    """
    from ..solver.video import probe_video

    info = info or probe_video(path)
    path = os.path.abspath(info.path)
    audio = has_audio(path)
    with all_or_nothing(scene):
        old_strips, old_clips = _video_strips(scene), scene_clips(scene)
        old_rec = video_record(scene)
        clip = _tag(bpy.data.movieclips.load(path, check_existing=False), "clip")
        clip.frame_start = FRAME_OFFSET
        se = scene.sequence_editor or scene.sequence_editor_create()
        movie = se.strips.new_movie(name=VIDEO_STRIP, filepath=path, channel=1,
                                    frame_start=FRAME_OFFSET)
        movie[ROLE] = "video"
        sound = None
        if audio:
            sound = se.strips.new_sound(name=SOUND_STRIP, filepath=path, channel=2,
                                        frame_start=FRAME_OFFSET)
            sound[ROLE] = "audio"
            _tag(sound.sound, "sound")
        cam = ensure_camera(scene, info.width, info.height, clip)
        # The new video is complete: only now drop the earlier one and take the plain names, so
        # a failure above leaves the earlier video in place (all_or_nothing removes the new one).
        _remove_strips(scene, old_strips)
        _remove_scene_clips(scene, [c for c in old_clips if c != clip])
        cleared = (old_rec is not None and os.path.abspath(old_rec["path"]) != path
                   and RESULT_RECORD in scene)
        if cleared:
            clear_result(scene)        # it describes the earlier video
        movie.name = VIDEO_STRIP
        if sound is not None:
            sound.name = SOUND_STRIP
            movie.channel, sound.channel = 1, 2
        else:
            movie.channel = 1
        set_scene_video_settings(scene, info.width, info.height, info.fps, info.frames)
        # F12 renders the 3D face through the camera; the strips are for playback, the sound and
        # the Sequencer (with use_sequencer on, a render would output the movie strip instead).
        scene.render.use_sequencer = False
        scene.active_clip = clip
        scene[VIDEO_RECORD] = {"path": path, "width": int(info.width), "height": int(info.height),
                               "fps": float(info.fps), "frames": int(info.frames)}
    return VideoSetup(clip, cam, movie, sound, info, cleared)


def read_video_frame(scene, frame: int) -> np.ndarray:
    """The BGR image of video frame ``frame`` (0-based) of the imported video (OpenCV decode)."""
    from ..solver.video import VideoError, read_frames

    rec = require_video(scene)
    for _, _, bgr in read_frames(rec["path"], start=frame, end=frame):
        return bgr
    raise VideoError(f"frame {frame} does not decode: {rec['path']}")


def current_video_frame(scene) -> int:
    rec = require_video(scene)
    return int(min(max(scene.frame_current - FRAME_OFFSET, 0), rec["frames"] - 1))


# --------------------------------------------------------------------------------------------
# The face: mesh, regions, FIXED, landmark vertices, muscles, actuation properties
# --------------------------------------------------------------------------------------------
def _material(name: str, rgba, role: str):
    mat = next((m for m in tagged(role, "materials")), None)
    if mat is None:
        mat = _tag(bpy.data.materials.new(name), role)
    mat.diffuse_color = rgba
    mat.roughness = 0.6
    mat.metallic = 0.0
    return mat


def _set_actuation_property(ob, actuator_id: str, value: float = 0.0) -> None:
    key = ACT_PREFIX + actuator_id
    ob[key] = float(value)
    spec = ACTUATORS[ACTUATOR_IDS.index(actuator_id)]
    ob.id_properties_ui(key).update(
        min=-10.0, max=10.0, soft_min=ACTUATION_RANGE[0], soft_max=ACTUATION_RANGE[1],
        description=f"Actuation of {actuator_id} ({'+'.join(spec.aus)}, group {spec.group}); "
                    f"1.0 = 10 mm insertion travel")


def add_face(scene, model, name: str = FACE_NAME):
    """Mesh object of ``model`` (generic face) with region/FIXED/LM_ groups and muscle lines.

    Vertex groups: one per Appendix A region (its name), ``FIXED`` (the Dirichlet nodes) and
    ``LM_<name>`` for each of the 14 landmark vertices; the landmark indices are also stored as the
    mesh's ID property ``facsplus_landmarks``.  The 36 ``facsplus_act_<id>`` properties start at 0.
    """
    verts = model_to_local(model.vertices)
    tris = np.asarray(model.triangles, dtype=np.int64)
    with all_or_nothing(scene):
        _remove_orphaned_muscle_lines()
        mesh = _tag(bpy.data.meshes.new(name), "face")
        mesh.from_pydata(verts.tolist(), [], tris.tolist())
        mesh.update()
        mesh.shade_smooth()
        mesh.materials.append(_material("FACS+ Skin", (0.62, 0.60, 0.58, 1.0), "skin"))
        mesh["facsplus_landmarks"] = {n: int(model.landmarks[n]) for n in LANDMARK_NAMES}
        ob = _tag(bpy.data.objects.new(name, mesh), "face")
        scene.collection.objects.link(ob)
        regions = np.asarray(model.vertex_region)
        for r, rname in enumerate(REGION_NAMES):
            idx = np.flatnonzero(regions == r)
            if idx.size:
                ob.vertex_groups.new(name=rname).add(idx.tolist(), 1.0, 'REPLACE')
        ob.vertex_groups.new(name="FIXED").add(np.flatnonzero(model.fixed).tolist(), 1.0, 'REPLACE')
        for n in LANDMARK_NAMES:
            ob.vertex_groups.new(name=f"LM_{n}").add([int(model.landmarks[n])], 1.0, 'REPLACE')
        ob["facsplus_model_hash"] = model.hash()
        for aid in ACTUATOR_IDS:
            _set_actuation_property(ob, aid)
        _add_muscle_lines(scene, ob, model)
        rec = video_record(scene)
        if rec is not None:   # a default place in front of the camera until Fit
            s = 0.5 * rec["height"] / max(np.ptp(model.vertices[:, 1]), 1.0)
            loc, rot, scl = similarity_to_transform((rec["width"] - 1) / 2, (rec["height"] - 1) / 2,
                                                    s, 0.0)
            ob.location, ob.rotation_euler, ob.scale = loc, rot, scl
    return ob


def _add_muscle_lines(scene, face, model):
    """A curve object (one poly spline per muscle, origin -> insertion) parented to the face."""
    curve = _tag(bpy.data.curves.new(MUSCLES_NAME, 'CURVE'), "muscles")
    curve.dimensions = '3D'
    curve.bevel_depth = 0.6 * MM
    curve.bevel_resolution = 1
    for m in model.muscles:
        path = np.asarray(m.path, dtype=np.float64)
        if len(path) < 2:
            path = np.stack([m.origin, m.insertion])
        pts = model_to_local(path)
        sp = curve.splines.new('POLY')
        sp.points.add(len(pts) - 1)
        co = np.ones((len(pts), 4))
        co[:, :3] = pts
        sp.points.foreach_set("co", co.ravel())
    curve.materials.append(_material("FACS+ Muscle", (0.75, 0.12, 0.10, 1.0), "muscle_material"))
    ob = _tag(bpy.data.objects.new(MUSCLES_NAME, curve), "muscles")
    scene.collection.objects.link(ob)
    ob.parent = face
    ob.show_in_front = True
    ob.hide_render = True
    ob.hide_select = True
    return ob


def _remove_orphaned_muscle_lines() -> None:
    """Muscle lines whose face was deleted (they cannot be selected, so Delete leaves them)."""
    for ob in tagged("muscles"):
        if ob.parent is None or ob.parent.get(ROLE) != "face":
            data = ob.data
            bpy.data.objects.remove(ob)
            if data is not None and data.users == 0:
                bpy.data.curves.remove(data)


def muscle_object(face):
    return next((c for c in face.children if c.get(ROLE) == "muscles"), None)


def remove_face(face) -> None:
    """Remove a FACS+ face with its mesh, muscle lines and animation."""
    for child in list(face.children):
        if child.get(ROLE) == "muscles":
            data = child.data
            bpy.data.objects.remove(child)
            if data is not None and data.users == 0:
                bpy.data.curves.remove(data)
    remove_actions(face)
    mesh = face.data
    bpy.data.objects.remove(face)
    if mesh is not None and mesh.users == 0:
        key = mesh.shape_keys
        if key is not None and key.animation_data is not None:
            key.animation_data_clear()
        bpy.data.meshes.remove(mesh)


def landmark_indices(face) -> dict[str, int]:
    stored = face.data.get("facsplus_landmarks")
    if stored is None:
        raise SceneError(f"{face.name} has no FACS+ landmark vertices")
    return {n: int(stored[n]) for n in LANDMARK_NAMES}


def _co(data_seq) -> np.ndarray:
    co = np.empty(len(data_seq) * 3, np.float32)
    data_seq.foreach_get("co", co)
    return co.reshape(-1, 3)


def face_vertices_local(face) -> np.ndarray:
    """Rest (basis) vertex positions in local metres (float64 of the stored float32)."""
    key = face.data.shape_keys
    src = key.reference_key.data if key is not None else face.data.vertices
    return _co(src).astype(np.float64)


def set_face_vertices(face, verts_mm: np.ndarray) -> None:
    """Set the rest shape (model-frame mm); every shape key keeps its offset from the basis."""
    new = model_to_local(verts_mm)
    mesh = face.data
    if len(new) != len(mesh.vertices):
        raise SceneError(f"{face.name} has {len(mesh.vertices)} vertices, the model {len(new)}")
    key = mesh.shape_keys
    if key is not None:
        basis = _co(key.reference_key.data).astype(np.float64)
        for kb in key.key_blocks:
            co = new if kb == key.reference_key else new + (_co(kb.data) - basis)
            kb.data.foreach_set("co", co.astype(np.float32).ravel())
    mesh.vertices.foreach_set("co", new.astype(np.float32).ravel())
    mesh.update()


def apply_placement(face, placement) -> None:
    """Fitted vertices + the object transform that projects the mesh onto the image (Fit)."""
    set_face_vertices(face, placement.vertices)
    t = np.asarray(placement.translation, dtype=np.float64)
    loc, rot, scl = similarity_to_transform(t[0], t[1], placement.scale, placement.roll_deg)
    face.rotation_mode = 'XYZ'
    face.location, face.rotation_euler, face.scale = loc, rot, scl
    face["facsplus_placement"] = {
        "frame": int(placement.frame), "image_size": [int(s) for s in placement.image_size],
        "scale": float(placement.scale), "roll_deg": float(placement.roll_deg),
        "translation": [float(t[0]), float(t[1])]}


# --------------------------------------------------------------------------------------------
# Landmark empties (Place / Fit / JSON)
# --------------------------------------------------------------------------------------------
def landmark_collection(scene, create: bool = False):
    coll = next((c for c in scene.collection.children if c.get(ROLE) == "landmarks"), None)
    if coll is None and create:
        coll = _tag(bpy.data.collections.new(LANDMARKS_NAME), "landmarks")
        scene.collection.children.link(coll)
    return coll


def set_landmark_empties(scene, points: dict, frame: int, image_size) -> list:
    """One empty per landmark at its pixel, in the image plane in front of the face."""
    width, height = image_size
    size = PX * 0.012 * max(width, height)
    with all_or_nothing(scene):
        coll = landmark_collection(scene, create=True)
        coll["facsplus_frame"] = int(frame)
        coll["facsplus_image_size"] = [int(width), int(height)]
        existing = {o.get("facsplus_landmark"): o for o in coll.objects}
        out = []
        for name in LANDMARK_NAMES:
            ob = existing.get(name)
            if ob is None:
                ob = _tag(bpy.data.objects.new(f"LM.{name}", None), "landmark")
                ob["facsplus_landmark"] = name
                coll.objects.link(ob)
                ob.empty_display_type = 'SPHERE'
                ob.show_name = True
                ob.show_in_front = True
                ob.lock_location[1] = True        # drag in the image plane only
                ob.lock_rotation = (True, True, True)
                ob.lock_scale = (True, True, True)
            ob.empty_display_size = size
            x, y = points[name]
            ob.location = pixel_to_world((x, y), LANDMARK_Y)
            out.append(ob)
    return out


def read_landmark_empties(scene) -> dict:
    """``{"frame", "image_size", "points"}`` from the empties (a mapping for parse_landmarks)."""
    coll = landmark_collection(scene)
    if coll is None:
        raise SceneError("no landmarks placed yet (FACS+ > Face > Place Landmarks)")
    points = {}
    for ob in coll.objects:
        name = ob.get("facsplus_landmark")
        if name:
            x, y = world_to_pixel(np.array(ob.matrix_world.translation))
            points[name] = [float(x), float(y)]
    size = coll.get("facsplus_image_size")
    return {"frame": int(coll.get("facsplus_frame", 0)),
            "image_size": [int(s) for s in size] if size is not None else None, "points": points}


def remove_landmark_empties(scene) -> None:
    coll = landmark_collection(scene)
    if coll is None:
        return
    for ob in list(coll.objects):
        bpy.data.objects.remove(ob)
    bpy.data.collections.remove(coll)


def default_landmarks(model, image_size) -> dict:
    """The generic face's landmarks centred in the image (the start when no face is detected)."""
    width, height = image_size
    v = np.asarray(model.vertices, dtype=np.float64)
    s = 0.55 * height / max(np.ptp(v[:, 1]), 1.0)
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    mid = (v[:, :2].max(0) + v[:, :2].min(0)) / 2.0
    out = {}
    for n in LANDMARK_NAMES:
        p = v[model.landmarks[n], :2] - mid
        x, y = centre + s * np.array([p[0], -p[1]])
        out[n] = (float(np.clip(x, 0, width - 1)), float(np.clip(y, 0, height - 1)))
    return out


# --------------------------------------------------------------------------------------------
# Shape keys, drivers, actions
# --------------------------------------------------------------------------------------------
def _clear_drivers_for(key, prefix: str) -> None:
    ad = key.animation_data
    if ad is None:
        return
    for fc in list(ad.drivers):
        if fc.data_path.startswith(f'key_blocks["{prefix}'):
            ad.drivers.remove(fc)


def bake_muscle_keys(face, U: np.ndarray, modes: np.ndarray | None = None,
                     n_modes: int = 0) -> list:
    """``muscle.<id>`` shape keys = basis + MM * U[:, j] (thesis §6.3), value 0, range [-0.5, 1.5].

    Replaces earlier FACS+ keys.  ``U`` is (3n, 36), the static responses K^-1 P in mm per unit
    actuation.  With ``n_modes`` the first modal shapes (Eq. 6.4) are added as ``mode.<k>``
    (1-based), each scaled so its largest vertex travel is 10 mm at value 1 (the actuation unit).
    """
    U = np.asarray(U, dtype=np.float64)
    n = len(face.data.vertices)
    if U.shape != (3 * n, len(ACTUATOR_IDS)):
        raise SceneError(f"muscle responses have shape {U.shape}, expected ({3 * n}, 36)")
    if face.data.shape_keys is None:
        face.shape_key_add(name="Basis", from_mix=False)
    key = face.data.shape_keys
    key.use_relative = True
    _clear_drivers_for(key, KEY_PREFIX)
    _clear_drivers_for(key, MODE_PREFIX)
    for kb in list(key.key_blocks):
        if kb.name.startswith((KEY_PREFIX, MODE_PREFIX)):
            face.shape_key_remove(kb)
    basis = face_vertices_local(face)
    columns = [(KEY_PREFIX + aid, dofs_to_local(U[:, j])) for j, aid in enumerate(ACTUATOR_IDS)]
    if modes is not None and n_modes > 0:
        modes = np.asarray(modes, dtype=np.float64)
        for k in range(min(n_modes, modes.shape[1])):
            d = modes[:, k].reshape(-1, 3)
            peak = np.abs(d).max() if np.abs(d).max() > 0 else 1.0
            # sign: make the largest component positive so the key is reproducible
            sign = np.sign(d.ravel()[np.abs(d).argmax()]) or 1.0
            columns.append((f"{MODE_PREFIX}{k + 1}", model_to_local(d * (10.0 * sign / peak))))
    out = []
    for name, offset in columns:
        kb = face.shape_key_add(name=name, from_mix=False)
        kb.data.foreach_set("co", (basis + offset).astype(np.float32).ravel())
        kb.slider_min, kb.slider_max = ACTUATION_RANGE
        kb.value = 0.0   # Blender 5.0 gives new keys value 1.0
        kb.relative_key = key.reference_key
        out.append(kb)
    face.data.update()
    return out


def add_actuation_drivers(face) -> list:
    """Driver on each ``muscle.<id>`` key: the face's ``facsplus_act_<id>`` (simple expression).

    A one-variable SCRIPTED driver whose expression is just the variable name is a Blender
    "simple expression": evaluated without Python, so it runs with auto-run scripts off.  The
    key's slider range [-0.5, 1.5] clamps the driven value (DESIGN.md's working range).
    """
    key = face.data.shape_keys
    if key is None:
        raise SceneError(f"{face.name} has no muscle shape keys (run Synthesize first)")
    _clear_drivers_for(key, KEY_PREFIX)
    out = []
    for aid in ACTUATOR_IDS:
        if ACT_PREFIX + aid not in face:
            _set_actuation_property(face, aid)
        kb = key.key_blocks.get(KEY_PREFIX + aid)
        if kb is None:
            raise SceneError(f"{face.name} has no shape key {KEY_PREFIX + aid}")
        fc = kb.driver_add("value")
        fc.keyframe_points.clear()          # no response curve: the value is the driver's output
        for m in list(fc.modifiers):
            fc.modifiers.remove(m)
        drv = fc.driver
        drv.type = 'SCRIPTED'
        for v in list(drv.variables):
            drv.variables.remove(v)
        var = drv.variables.new()
        var.name = "a"
        var.type = 'SINGLE_PROP'
        var.targets[0].id_type = 'OBJECT'
        var.targets[0].id = face
        var.targets[0].data_path = f'["{ACT_PREFIX}{aid}"]'
        drv.expression = "a"
        out.append(fc)
    return out


def set_actuations(face, actuations: np.ndarray) -> None:
    """Write a 36-vector into the ``facsplus_act_<id>`` properties (drivers follow)."""
    a = np.asarray(actuations, dtype=np.float64).ravel()
    if a.shape != (len(ACTUATOR_IDS),):
        raise SceneError(f"expected 36 actuations, got {a.shape}")
    for aid, value in zip(ACTUATOR_IDS, a):
        face[ACT_PREFIX + aid] = float(value)
    face.update_tag()   # an ID-property change alone does not re-run the drivers


_INTERP = {name: bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items[name].value
           for name in ("CONSTANT", "LINEAR", "BEZIER")}


def bake_action(idblock, name: str, channels: list[tuple[str, int, str]], frames: np.ndarray,
                values: np.ndarray, *, role: str, interpolation: str = "LINEAR"):
    """A new slotted action on ``idblock`` with one F-curve per channel, written in bulk.

    ``channels``: (data_path, index, group); ``values`` (N, len(channels)); ``frames`` (N,) scene
    frames.  Blender 5.0 layered actions: action -> slot -> channelbag -> fcurves, keys added with
    ``keyframe_points.add`` + ``foreach_set`` (two orders of magnitude faster than inserting).
    """
    from bpy_extras import anim_utils

    frames = np.asarray(frames, dtype=np.float64).ravel()
    values = np.asarray(values, dtype=np.float64).reshape(len(frames), len(channels))
    ad = idblock.animation_data or idblock.animation_data_create()
    kept = animators_action(idblock)
    if kept is not None:        # not FACS+'s to delete: a fake user keeps it in the file
        kept.use_fake_user = True
    action = _tag(bpy.data.actions.new(name), role)
    ad.action = action
    slot = action.slots.new(id_type=idblock.id_type, name=idblock.name)
    ad.action_slot = slot
    cbag = anim_utils.action_ensure_channelbag_for_slot(action, slot)
    n = len(frames)
    co = np.empty((n, 2), np.float32)
    co[:, 0] = frames
    interp = np.full(n, _INTERP[interpolation], np.int32)
    for c, (path, index, group) in enumerate(channels):
        fc = cbag.fcurves.new(path, index=index, group_name=group)
        fc.keyframe_points.add(n)
        co[:, 1] = values[:, c]
        fc.keyframe_points.foreach_set("co", co.ravel())
        fc.keyframe_points.foreach_set("interpolation", interp)
        fc.update()   # sorts keys and computes handles
    return action


def animators_action(idblock):
    """The action assigned to ``idblock`` if it is not one FACS+ made (the animator's), else None."""
    ad = idblock.animation_data
    action = ad.action if ad is not None else None
    return action if action is not None and action.get(ROLE) not in ("result", "demo") else None


def remove_actions(idblock, roles=("result", "demo")) -> None:
    """Unassign and delete FACS+ actions of ``idblock`` (replace-on-rerun)."""
    ad = idblock.animation_data
    if ad is not None and ad.action is not None and ad.action.get(ROLE) in roles:
        action = ad.action
        ad.action = None
        if action.users == 0:
            bpy.data.actions.remove(action)
    for action in [a for a in bpy.data.actions if a.get(ROLE) in roles and a.users == 0]:
        bpy.data.actions.remove(action)


def actuation_channels() -> list[tuple[str, int, str]]:
    return [(f'["{ACT_PREFIX}{aid}"]', 0, "FACS+ actuations") for aid in ACTUATOR_IDS]


def key_expression_demo(face, names=EXPRESSION_NAMES, *, ramp: int = 10, hold: int = 10,
                        start: int = 1, scale: float = 1.0):
    """Key each library expression as neutral -> expression -> neutral on the actuation properties.

    Returns (action, last_frame).  Uses the same channels as a conversion result, so the demo
    plays through the same drivers.
    """
    ad = face.animation_data
    if ad is not None and ad.action is not None and ad.action.get(ROLE) == "result":
        raise SceneError(f"{face.name} holds an analysis result; Clear Result first (the demo "
                         "would replace its keys)")
    frames, rows = [], []
    f = start
    zero = np.zeros(len(ACTUATOR_IDS))
    for name in names:
        a = expression_actuations(name, scale)
        for df, v in ((0, zero), (ramp, a), (ramp + hold, a), (2 * ramp + hold, zero)):
            frames.append(f + df)
            rows.append(v)
        f += 2 * ramp + hold + 2
    remove_actions(face)
    action = bake_action(face, DEMO_ACTION, actuation_channels(), np.array(frames),
                         np.array(rows), role="demo", interpolation="BEZIER")
    return action, int(frames[-1])


# --------------------------------------------------------------------------------------------
# A conversion result -> scene (the CLI's .blend, Analyze, Load FACS+ result)
# --------------------------------------------------------------------------------------------
def _transform_channels() -> list[tuple[str, int, str]]:
    return ([("location", i, "Object Transforms") for i in range(3)]
            + [("rotation_euler", i, "Object Transforms") for i in range(3)]
            + [("scale", i, "Object Transforms") for i in range(3)])


MARKER_PREFIX = "FACS+ "


def _add_result_markers(scene, result, placement) -> None:
    """Timeline markers: the placement frame, and where tracking is lost and found again."""
    scene.timeline_markers.new(f"{MARKER_PREFIX}placement",
                               frame=int(placement.frame) + FRAME_OFFSET)
    ok = np.asarray(result.success, dtype=bool)
    frames = np.asarray(result.frames, dtype=np.int64)
    change = np.flatnonzero(np.diff(np.r_[True, ok].astype(np.int8)))   # where success flips
    for i in change:
        scene.timeline_markers.new(f"{MARKER_PREFIX}{'found' if ok[i] else 'lost'}",
                                   frame=int(frames[i]) + FRAME_OFFSET)


def _remove_result_markers(scene) -> None:
    for m in [m for m in scene.timeline_markers if m.name.startswith(MARKER_PREFIX)]:
        scene.timeline_markers.remove(m)


def remove_result(scene) -> None:
    """Remove an earlier conversion's animation from the scene's face (clip and face stay)."""
    remove_recognition(scene)
    _remove_result_markers(scene)
    face = face_object(scene)
    if face is not None:
        remove_actions(face, roles=("result",))
    for action in [a for a in bpy.data.actions if a.get(ROLE) == "result" and a.users == 0]:
        bpy.data.actions.remove(action)
    if RESULT_RECORD in scene:
        del scene[RESULT_RECORD]


def scene_placement(face, model):
    """The ``Placement`` a fitted face in the scene records (Fit / an earlier result).

    A CSV result carries no mesh; its landmarks and pose are relative to this placement.
    """
    from ..solver.placement import Placement

    rec = face.get("facsplus_placement") if face is not None else None
    if rec is None:
        raise SceneError("the result holds no placement: Place and Fit the face on its landmark "
                         "frame first, or load the .npz result")
    if face.get("facsplus_model_hash") != model.hash():
        raise SceneError(f"{face.name} was built from another face model than the result")
    rec = rec.to_dict()
    return Placement(frame=int(rec["frame"]), image_size=tuple(rec["image_size"]),
                     scale=float(rec["scale"]), roll_deg=float(rec["roll_deg"]),
                     translation=np.array(rec["translation"], dtype=np.float64),
                     vertices=local_to_model(face_vertices_local(face)), landmarks_px={})


def clear_result(scene) -> None:
    """Remove the conversion's animation, markers and recognition; the face returns to its
    fitted rest pose (placement transform, actuations 0)."""
    face = face_object(scene)
    with all_or_nothing(scene):
        remove_result(scene)
        if face is not None:
            set_actuations(face, np.zeros(len(ACTUATOR_IDS)))
            rec = face.get("facsplus_placement")
            if rec is not None:
                t = rec["translation"]
                loc, rot, scl = similarity_to_transform(t[0], t[1], rec["scale"], rec["roll_deg"])
                face.location, face.rotation_euler, face.scale = loc, rot, scl


def write_conversion(scene, result, face=None) -> dict:
    """Put a ``ConversionResult`` into ``scene`` (DESIGN.md ".blend"); returns timings in seconds.

    Video (clip, movie and sound strips, camera, rate, range) unless the scene already shows the
    same file; the fitted face with ``muscle.<id>`` keys and simple-expression drivers; one slotted
    action with per-frame keys of the 36 ``facsplus_act_<id>`` properties and of the face's
    location/rotation/scale from the pose, video frame i on scene frame i + 1.  Re-running replaces
    the earlier result's action, keys and drivers (no duplicates).
    """
    import time

    t0 = time.perf_counter()
    info = result.video
    model, placement = result.model, result.placement
    frames = np.asarray(result.frames, dtype=np.int64)
    actuations = np.asarray(result.actuations, dtype=np.float64)
    pose = np.asarray(result.pose, dtype=np.float64)
    if len(frames) == 0:
        raise SceneError("the result has no frames")
    if actuations.shape != (len(frames), len(ACTUATOR_IDS)) or pose.shape != (len(frames), 4):
        raise SceneError(f"result arrays do not match its {len(frames)} frames")
    physics = result.physics
    responses = getattr(result, "responses", None)
    if responses is None:
        responses = None if physics is None else getattr(physics, "U", None)
    if responses is None:
        raise SceneError("the result carries no muscle responses (physics)")
    n = len(model.vertices)
    face = face or face_object(scene)
    if placement is None:   # a CSV holds no mesh: use the placement of the face in the scene
        placement = scene_placement(face, model)
    if np.shape(responses) != (3 * n, len(ACTUATOR_IDS)) or np.shape(placement.vertices) != (n, 3):
        raise SceneError(f"the result's muscle responses {np.shape(responses)} or placement "
                         f"{np.shape(placement.vertices)} does not fit its {n}-vertex face model")
    rec = video_record(scene)
    path = os.path.abspath(info.path) if info.path else ""
    if not path:            # a CSV names no video: the scene's video must be the one
        if rec is None and (info.width <= 0 or info.height <= 0):
            raise SceneError("the result names no video: import the video first")
        if rec is not None and info.width > 0 and (rec["width"], rec["height"]) != (
                info.width, info.height):
            raise SceneError(f"the result is for a {info.width}x{info.height} video, the scene's "
                             f"is {rec['width']}x{rec['height']}")
    elif rec is None and not os.path.isfile(path) and not (info.fps > 0 and info.width > 0):
        raise SceneError(f"the result's video is missing and names no size/rate: {path}")
    elif rec is not None and os.path.abspath(rec["path"]) != path and not os.path.isfile(path):
        # Its video is not here to import: the scene's must look the same (the file moved).
        theirs = (int(info.width), int(info.height), int(info.frames), float(info.fps))
        ours = (int(rec["width"]), int(rec["height"]), int(rec["frames"]), float(rec["fps"]))
        if theirs[:3] != ours[:3] or abs(theirs[3] - ours[3]) > 1e-3 * ours[3]:
            raise SceneError(
                "the result is for a {}x{}, {}-frame, {:g} frames/s video ({}), the scene's is "
                "{}x{}, {} frames, {:g} frames/s".format(*theirs, os.path.basename(path), *ours))
    with all_or_nothing(scene):
        if path and (rec is None or os.path.abspath(rec["path"]) != path):
            if os.path.isfile(path):
                import_video(scene, path, info=info)
            elif rec is None:   # a result from another machine: match its geometry, no clip
                set_scene_video_settings(scene, info.width, info.height, info.fps, info.frames)
                ensure_camera(scene, info.width, info.height)
        elif rec is None:       # CSV into a scene without a video: camera and size only
            scene.render.resolution_x, scene.render.resolution_y = info.width, info.height
            scene.render.resolution_percentage = 100
            ensure_camera(scene, info.width, info.height)
        if face is not None and (len(face.data.vertices) != len(model.vertices)
                                 or face.get("facsplus_model_hash") != model.hash()):
            remove_face(face)
            face = None
        if face is None:
            face = add_face(scene, model)
        remove_result(scene)
        apply_placement(face, placement)
        t1 = time.perf_counter()
        bake_muscle_keys(face, responses)
        add_actuation_drivers(face)
        t_keys = time.perf_counter() - t1
        t_new, s_new, roll_new = compose_pose(placement, model, pose)
        loc, rot, scl = similarity_to_transform(t_new[:, 0], t_new[:, 1], s_new, roll_new)
        # unwrap the roll so linear interpolation between frames never spins the face around
        rot[:, 1] = np.unwrap(rot[:, 1])
        values = np.concatenate([actuations, loc, rot, scl], axis=1)
        t1 = time.perf_counter()
        bake_action(face, RESULT_ACTION, actuation_channels() + _transform_channels(),
                    frames + FRAME_OFFSET, values, role="result", interpolation="LINEAR")
        t_bake = time.perf_counter() - t1
        set_actuations(face, actuations[0])
        face.location, face.rotation_euler, face.scale = loc[0], rot[0], scl[0]
        _add_result_markers(scene, result, placement)
        scene[RESULT_RECORD] = {
            "video": path or (rec or {}).get("path", ""), "first_frame": int(frames[0]),
            "last_frame": int(frames[-1]), "frames": int(len(frames)),
            "model_hash": model.hash(), "frames_failed": int(np.count_nonzero(~np.asarray(
                result.success, dtype=bool)))}
        scene.frame_current = int(frames[0]) + FRAME_OFFSET
    return {"shape_keys": t_keys, "keyframes": t_bake, "total": time.perf_counter() - t0}


def evaluated_landmarks_px(scene, face, depsgraph=None) -> np.ndarray:
    """(14, 2) pixels of the face's landmark vertices as the scene camera sees them now.

    Projects the *evaluated* mesh (shape keys and drivers applied) with
    ``bpy_extras.object_utils.world_to_camera_view`` and DESIGN.md's ``x = u W - 0.5``,
    ``y = (1 - v) H - 0.5``: the check that a .blend reproduces the CSV's ``lm_*``.
    """
    from bpy_extras.object_utils import world_to_camera_view

    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    ev = face.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    try:
        idx = landmark_indices(face)
        W, H = scene.render.resolution_x, scene.render.resolution_y
        out = np.empty((len(LANDMARK_NAMES), 2))
        mw = ev.matrix_world
        for i, n in enumerate(LANDMARK_NAMES):
            co = world_to_camera_view(scene, scene.camera, mw @ mesh.vertices[idx[n]].co)
            out[i] = (co.x * W - 0.5, (1.0 - co.y) * H - 0.5)
    finally:
        ev.to_mesh_clear()
    return out


def scene_state(scene=None) -> dict:
    """A comparable summary of everything FACS+ touches: datablock names, strips, scene settings,
    object transforms, shape keys, FACS+ ID properties (rollback checks, tests, debugging)."""
    scene = scene or bpy.context.scene

    def props(idb):
        return {k: (v.to_dict() if hasattr(v, "to_dict") else (v.to_list() if hasattr(v, "to_list")
                                                                 else v))
                for k, v in idb.items() if k.startswith("facsplus")}

    objects = {}
    for ob in bpy.data.objects:
        entry = {"type": ob.type, "parent": ob.parent.name if ob.parent else None,
                 "matrix": [round(x, 9) for row in ob.matrix_world for x in row],
                 "props": props(ob), "action": (ob.animation_data.action.name
                                                if ob.animation_data and ob.animation_data.action
                                                else None)}
        if ob.type == 'MESH':
            key = ob.data.shape_keys
            entry["vertices"] = len(ob.data.vertices)
            entry["vertex_hash"] = hash(_co(ob.data.vertices).tobytes())
            entry["shape_keys"] = [kb.name for kb in key.key_blocks] if key else []
            entry["drivers"] = (sorted(fc.data_path for fc in key.animation_data.drivers)
                                if key and key.animation_data else [])
            entry["groups"] = [g.name for g in ob.vertex_groups]
        objects[ob.name] = entry
    se = scene.sequence_editor
    return {
        "datablocks": {k: sorted(v) for k, v in datablock_names().items()},
        "strips": sorted((s.name, s.type, s.channel, s.frame_final_start, s.frame_final_end)
                         for s in se.strips_all) if se else None,
        "settings": {".".join(p): (getattr(_get_path(scene, p), "name", None)
                                   if p[-1] in ("camera", "active_clip") else _get_path(scene, p))
                     for p in _SCENE_SETTINGS},
        "scene_props": props(scene),
        "markers": sorted((m.name, m.frame) for m in scene.timeline_markers),
        "objects": objects,
    }


# --------------------------------------------------------------------------------------------
# Recognition (thesis ch. 6-7): markers at phase boundaries, fitted curves beside the raw ones
# --------------------------------------------------------------------------------------------
RECOGNITION_RECORD = "facsplus_recognition"   # scene ID property: events, rankings, marker names
FIT_PREFIX = "facsplus_fit_"
FIT_GROUP = "FACS+ phase fits"


def result_series(scene, face):
    """(frames (T,) video frames, actuations (T, 36), timestamps (T,) s) from the result action.

    The keyframes are the conversion's own values (one per analysed frame), so the analysis can
    run on the scene after the .npz is gone; timestamps are frame / the video's rate (the scene's
    when no video is recorded), so a changed scene rate does not move the phases.
    """
    from bpy_extras import anim_utils

    ad = face.animation_data
    if ad is None or ad.action is None or ad.action.get(ROLE) != "result":
        raise SceneError(f"{face.name} has no FACS+ result (Analyze or Load FACS+ Result first)")
    cbag = anim_utils.animdata_get_channelbag_for_assigned_slot(ad)
    columns, frames = [], None
    for aid in ACTUATOR_IDS:
        fc = cbag.fcurves.find(f'["{ACT_PREFIX}{aid}"]')
        if fc is None:
            raise SceneError(f"the result action has no curve for {aid}")
        co = np.empty(len(fc.keyframe_points) * 2, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        co = co.reshape(-1, 2)
        if frames is None:
            frames = co[:, 0]
        elif co.shape[0] != frames.shape[0]:
            raise SceneError(f"the result curve of {aid} has {co.shape[0]} keys, not {frames.shape[0]}")
        columns.append(co[:, 1])
    video_frames = np.rint(frames).astype(np.int64) - FRAME_OFFSET
    rec = video_record(scene)
    fps = float(rec["fps"]) if rec is not None and rec.get("fps", 0) > 0 else (
        scene.render.fps / scene.render.fps_base)
    return video_frames, np.stack(columns, axis=1).astype(np.float64), video_frames / fps


def remove_recognition(scene, face=None) -> None:
    """Remove the markers, fitted curves and record of an earlier recognition."""
    rec = scene.get(RECOGNITION_RECORD)
    if rec is not None:
        names = set(rec.to_dict().get("markers", {}))
        for m in [m for m in scene.timeline_markers if m.name in names]:
            scene.timeline_markers.remove(m)
        del scene[RECOGNITION_RECORD]
    face = face or face_object(scene)
    if face is None:
        return
    ad = face.animation_data
    if ad is not None and ad.action is not None:
        from bpy_extras import anim_utils

        cbag = anim_utils.animdata_get_channelbag_for_assigned_slot(ad)
        if cbag is not None:
            for fc in [fc for fc in cbag.fcurves if fc.data_path.startswith(f'["{FIT_PREFIX}')]:
                cbag.fcurves.remove(fc)
    for key in [k for k in face.keys() if k.startswith(FIT_PREFIX)]:
        del face[key]


def write_recognition(scene, face, recognitions, markers, fitted) -> dict:
    """Markers ``<class>#<k>:<phase>`` and the per-actuator phase fits as F-curves.

    ``markers``: (name, video frame) pairs (``recognition.timeline_markers``); ``fitted``: per
    event ``{actuator id: (series indices, values)}`` (``analysis.fitted_curves``), keyed on
    ``facsplus_fit_<id>`` properties of the face in the result action, group "FACS+ phase fits",
    so the Graph Editor shows each fit beside its raw ``facsplus_act_<id>`` curve (§6.1.2).
    """
    from bpy_extras import anim_utils

    frames, _, _ = result_series(scene, face)
    with all_or_nothing(scene):
        remove_recognition(scene, face)
        for name, video_frame in markers:
            scene.timeline_markers.new(name, frame=int(video_frame) + FRAME_OFFSET)
        cbag = anim_utils.animdata_get_channelbag_for_assigned_slot(face.animation_data)
        merged: dict[str, list] = {}
        for per_event in fitted:
            for aid, (idx, y) in per_event.items():
                keep = np.isfinite(y)
                merged.setdefault(aid, []).append(np.c_[frames[np.asarray(idx)[keep]] + FRAME_OFFSET,
                                                        np.asarray(y)[keep]])
        for aid, parts in merged.items():
            co = np.concatenate(parts).astype(np.float32)
            if not len(co):
                continue
            face[FIT_PREFIX + aid] = 0.0
            fc = cbag.fcurves.new(f'["{FIT_PREFIX}{aid}"]', index=0, group_name=FIT_GROUP)
            fc.keyframe_points.add(len(co))
            fc.keyframe_points.foreach_set("co", co.ravel())
            fc.keyframe_points.foreach_set("interpolation",
                                           np.full(len(co), _INTERP["LINEAR"], np.int32))
            fc.update()
        # ID properties hold numbers and dicts (no strings in arrays): name -> value maps
        record = {"markers": {n: int(f) + FRAME_OFFSET for n, f in markers},
                  "events": [{"start": int(r.start_frame), "end": int(r.end_frame),
                              "ranking": {c: float(s) for c, s in r.ranking}}
                             for r in recognitions]}
        scene[RECOGNITION_RECORD] = record
    return record
