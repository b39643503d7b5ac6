# SPDX-License-Identifier: GPL-3.0-or-later
"""Import a face video: movie clip, movie and sound strips, orthographic camera, rate and range."""
import bpy
from bpy_extras.io_utils import ImportHelper

from ..facsplus_addon import scene as scene_io
from ._common import reports_errors

VIDEO_GLOB = "*.mp4;*.m4v;*.mov;*.avi;*.mkv;*.webm;*.mpg;*.mpeg;*.ogv;*.mts;*.m2ts;*.wmv;*.flv"


def show_camera_view(context, clip) -> None:
    """In the UI: look through the FACS+ camera and show the clip in Movie Clip editors."""
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        space = area.spaces.active
        if area.type == 'VIEW_3D' and space.region_3d is not None:
            space.region_3d.view_perspective = 'CAMERA'
        elif area.type == 'CLIP_EDITOR':
            space.clip = clip
        area.tag_redraw()


class FACSPLUS_OT_import_video(bpy.types.Operator, ImportHelper):
    """Import a face video: clip, movie and sound strips, orthographic camera showing the clip,
    scene frame rate, range (video frame i = scene frame i+1) and render size"""

    bl_idname = "facsplus.import_video"
    bl_label = "Import Video"
    bl_options = {'REGISTER', 'UNDO'}

    filter_glob: bpy.props.StringProperty(default=VIDEO_GLOB, options={'HIDDEN'})

    @reports_errors
    def execute(self, context):
        setup = scene_io.import_video(context.scene, self.filepath)
        show_camera_view(context, setup.clip)
        info = setup.info
        self.report({'INFO'}, f"FACS+: {info.width}x{info.height}, {info.fps:g} frames/s, "
                              f"{info.frames} frames" + (", with sound" if setup.sound_strip else "")
                              + ("; the earlier video's result was removed" if setup.cleared_result
                                 else ""))
        return {'FINISHED'}


CLASSES = (FACSPLUS_OT_import_video,)
