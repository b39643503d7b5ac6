# SPDX-License-Identifier: GPL-3.0-or-later
"""The generic FACS+ face: add it, place the 14 landmarks, fit it, landmark JSON in and out."""
import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..facsplus_addon import scene as scene_io
from ._common import reports_errors


def _model():
    from ..solver.facemodel import generic_face

    return generic_face()


def _video_size(scene) -> tuple[int, int]:
    rec = scene_io.require_video(scene)
    return int(rec["width"]), int(rec["height"])


def _select_only(context, objects) -> None:
    view_layer = context.view_layer
    for ob in view_layer.objects:
        if ob is not None:      # an object removed in this operator may still have a base
            ob.select_set(False)
    for ob in objects:
        if view_layer.objects.get(ob.name) is not None:
            ob.select_set(True)
    if objects and view_layer.objects.get(objects[0].name) is not None:
        view_layer.objects.active = objects[0]


class FACSPLUS_OT_add_face(bpy.types.Operator):
    """Add the generic FACS+ face (80 regions, 36 muscles): mesh with region, FIXED and landmark
    vertex groups, muscle lines, and the 36 facsplus_act_<id> actuation properties"""

    bl_idname = "facsplus.add_face"
    bl_label = "Add FACS+ Face"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        scene = context.scene
        if scene_io.face_object(scene) is not None:
            raise scene_io.SceneError("the scene already has a FACS+ face")
        model = _model()
        face = scene_io.add_face(scene, model)
        _select_only(context, [face])
        self.report({'INFO'}, f"FACS+: face with {len(model.vertices)} vertices, "
                              f"{len(model.triangles)} triangles, {len(model.muscles)} muscles")
        return {'FINISHED'}


class FACSPLUS_OT_place_landmarks(bpy.types.Operator):
    """Put the 14 landmark empties on the current frame, found automatically when a face is
    detected; drag them onto the face in the camera view, then Fit"""

    bl_idname = "facsplus.place_landmarks"
    bl_label = "Place Landmarks"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        scene = context.scene
        width, height = _video_size(scene)
        from ..solver.placement import NoFaceError, detect_landmarks
        from ..solver.video import to_gray

        frame = scene_io.current_video_frame(scene)
        gray = to_gray(scene_io.read_video_frame(scene, frame))
        try:
            points = detect_landmarks(gray)
            found = True
        except NoFaceError:
            points = scene_io.default_landmarks(_model(), (width, height))
            found = False
        # a detector may return points on the border's far side of a pixel centre
        points = {n: (min(max(float(x), 0.0), width - 1.0), min(max(float(y), 0.0), height - 1.0))
                  for n, (x, y) in points.items()}
        empties = scene_io.set_landmark_empties(scene, points, frame, (width, height))
        _select_only(context, empties)
        if found:
            self.report({'INFO'}, f"FACS+: face found on video frame {frame}; check the 14 "
                                  "landmarks, then Fit")
        else:
            self.report({'WARNING'}, f"FACS+: no face found on video frame {frame}; drag the 14 "
                                     "landmarks onto the face, then Fit")
        return {'FINISHED'}


def placed_landmarks(scene):
    """The empties as a validated ``LandmarkSet`` (partial or out-of-image -> LandmarkError)."""
    from ..solver.landmarks import parse_landmarks

    size = _video_size(scene)
    data = scene_io.read_landmark_empties(scene)
    placed_on = data["image_size"]
    if placed_on is not None and tuple(placed_on) != tuple(size):
        raise scene_io.SceneError(f"the landmarks were placed on a {placed_on[0]}x{placed_on[1]} "
                                  f"video, this one is {size[0]}x{size[1]}: Place Landmarks again")
    data["image_size"] = list(size)      # the empties' pixels are on the imported video
    return parse_landmarks(data, size, source="placed landmarks")


class FACSPLUS_OT_fit_face(bpy.types.Operator):
    """Fit the face to the landmark empties: similarity plus smooth non-rigid warp; the mesh then
    projects onto the image through the FACS+ camera"""

    bl_idname = "facsplus.fit_face"
    bl_label = "Fit Face"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        scene = context.scene
        landmarks = placed_landmarks(scene)
        from ..solver.placement import fit_face

        model = _model()
        face = scene_io.face_object(scene)
        if face is not None and face.get("facsplus_model_hash") != model.hash():
            raise scene_io.SceneError(f"{face.name} was built from another face model; "
                                      "delete it and add the FACS+ face again")
        placement = fit_face(model, landmarks.points, landmarks.image_size, frame=landmarks.frame)
        with scene_io.all_or_nothing(scene):
            if face is None:
                face = scene_io.add_face(scene, model)
            scene_io.apply_placement(face, placement)
        self.report({'INFO'}, f"FACS+: fitted on video frame {landmarks.frame}: "
                              f"{placement.scale:.3g} px/mm, roll {placement.roll_deg:+.1f}°")
        return {'FINISHED'}


class FACSPLUS_OT_export_landmarks(bpy.types.Operator, ExportHelper):
    """Save the placed landmarks as DESIGN.md landmark JSON (for facsplus convert --landmarks)"""

    bl_idname = "facsplus.export_landmarks"
    bl_label = "Export Landmarks"
    bl_options = {'REGISTER'}

    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="*.json", options={'HIDDEN'})

    @reports_errors
    def execute(self, context):
        from ..solver.landmarks import save_landmarks

        landmarks = placed_landmarks(context.scene)
        save_landmarks(self.filepath, landmarks)
        self.report({'INFO'}, f"FACS+: saved 14 landmarks of video frame {landmarks.frame} to "
                              f"{bpy.path.basename(self.filepath)}")
        return {'FINISHED'}


class FACSPLUS_OT_import_landmarks(bpy.types.Operator, ImportHelper):
    """Load landmark JSON (DESIGN.md) as the landmark empties and go to its frame"""

    bl_idname = "facsplus.import_landmarks"
    bl_label = "Import Landmarks"
    bl_options = {'REGISTER', 'UNDO'}

    filter_glob: bpy.props.StringProperty(default="*.json", options={'HIDDEN'})

    @reports_errors
    def execute(self, context):
        from ..solver.landmarks import load_landmarks

        scene = context.scene
        size = _video_size(scene)
        landmarks = load_landmarks(self.filepath, size)
        rec = scene_io.require_video(scene)
        if landmarks.frame >= rec["frames"]:
            raise scene_io.SceneError(f"landmark frame {landmarks.frame} is past the video's last "
                                      f"frame {rec['frames'] - 1}")
        with scene_io.all_or_nothing(scene):
            empties = scene_io.set_landmark_empties(scene, landmarks.points, landmarks.frame, size)
            scene.frame_current = landmarks.frame + scene_io.FRAME_OFFSET
        _select_only(context, empties)
        self.report({'INFO'}, f"FACS+: 14 landmarks on video frame {landmarks.frame}")
        return {'FINISHED'}


CLASSES = (FACSPLUS_OT_add_face, FACSPLUS_OT_place_landmarks, FACSPLUS_OT_fit_face,
           FACSPLUS_OT_export_landmarks, FACSPLUS_OT_import_landmarks)
