# SPDX-License-Identifier: GPL-3.0-or-later
"""Synthesis (thesis §6.3): muscle shape keys from the FEM face, expressions as actuation sets."""
import bpy

from ..facsplus_addon import scene as scene_io
from ..facsplus_addon.properties import EXPRESSION_ITEMS
from ._common import reports_errors


def _physics():
    from ..solver.facemodel import generic_face
    from ..solver.physics import face_physics

    return face_physics(generic_face())


class FACSPLUS_OT_synthesize(bpy.types.Operator):
    """Bake the 36 static muscle responses K⁻¹P of the FEM face as muscle.<id> shape keys driven by
    the facsplus_act_<id> properties (optionally the first modes as mode.<k>)"""

    bl_idname = "facsplus.synthesize"
    bl_label = "Synthesize Muscle Keys"
    bl_options = {'REGISTER', 'UNDO'}

    n_modes: bpy.props.IntProperty(name="Modes", default=-1, min=-1, max=80,
                                   description="Modal shapes to add as mode.<k> (-1: the panel's value)")

    @reports_errors
    def execute(self, context):
        scene = context.scene
        face = scene_io.require_face(scene)
        physics = _physics()
        n_modes = self.n_modes if self.n_modes >= 0 else scene.facsplus.n_modes
        with scene_io.all_or_nothing(scene):
            keys = scene_io.bake_muscle_keys(face, physics.U, physics.modes, n_modes)
            scene_io.add_actuation_drivers(face)
        self.report({'INFO'}, f"FACS+: {len(keys)} shape keys on {face.name}")
        return {'FINISHED'}


class FACSPLUS_OT_apply_expression(bpy.types.Operator):
    """Set the face's actuations to an expression of the library (FACS prototype)"""

    bl_idname = "facsplus.apply_expression"
    bl_label = "Apply Expression"
    bl_options = {'REGISTER', 'UNDO'}

    expression: bpy.props.EnumProperty(name="Expression", items=EXPRESSION_ITEMS)
    strength: bpy.props.FloatProperty(name="Strength", default=1.0, min=-0.5, max=1.5)
    neutral: bpy.props.BoolProperty(name="Neutral", default=False,
                                    description="Set every actuation to 0 instead")

    def invoke(self, context, event):
        settings = context.scene.facsplus
        self.expression, self.strength = settings.expression, settings.expression_strength
        return self.execute(context)

    @reports_errors
    def execute(self, context):
        import numpy as np

        from ..solver.actuators import expression_actuations

        face = scene_io.require_face(context.scene)
        a = np.zeros(36) if self.neutral else expression_actuations(self.expression, self.strength)
        scene_io.set_actuations(face, a)
        self.report({'INFO'}, "FACS+: neutral" if self.neutral else
                    f"FACS+: {self.expression} at {self.strength:g}")
        return {'FINISHED'}


class FACSPLUS_OT_key_expressions(bpy.types.Operator):
    """Key every library expression (neutral → expression → neutral) as a demonstration action"""

    bl_idname = "facsplus.key_expressions"
    bl_label = "Key Expression Demo"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        scene = context.scene
        face = scene_io.require_face(scene)
        if face.data.shape_keys is None or not any(
                kb.name.startswith(scene_io.KEY_PREFIX) for kb in face.data.shape_keys.key_blocks):
            raise scene_io.SceneError("no muscle shape keys yet: run Synthesize first")
        from .analysis import kept_action_note

        note = kept_action_note(face)
        with scene_io.all_or_nothing(scene):
            action, last = scene_io.key_expression_demo(face, start=scene.frame_start)
            if scene_io.video_record(scene) is None:
                scene.frame_end = last
        if note is not None:
            self.report({'WARNING'}, note)
        self.report({'INFO'}, f"FACS+: action '{action.name}', frames {scene.frame_start}–{last}")
        return {'FINISHED'}


CLASSES = (FACSPLUS_OT_synthesize, FACSPLUS_OT_apply_expression, FACSPLUS_OT_key_expressions)
