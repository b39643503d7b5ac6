# SPDX-License-Identifier: GPL-3.0-or-later
"""Analyze (the conversion in a worker thread, progress bar, ESC) and Load FACS+ Result.

The heavy work is ``solver.pipeline.run_conversion`` (no bpy) in :class:`facsplus_addon.worker.Job`;
the modal operator only polls it from a window timer and does all ``bpy`` writes in ``modal()`` on
the main thread.  ``execute()`` runs the same steps synchronously (background, scripts, tests).
"""
from __future__ import annotations

import traceback

import bpy
from bpy_extras.io_utils import ImportHelper

from ..facsplus_addon import scene as scene_io
from ..facsplus_addon.worker import Job
from ._common import one_line, reports_errors, tag_redraw, user_errors


def conversion_inputs(scene) -> dict:
    """``run_conversion`` arguments from the scene: the video, the placed landmarks (or automatic
    placement when none are placed) and the optional frame range.  Raises on bad input."""
    from .face import placed_landmarks

    rec = scene_io.require_video(scene)
    landmarks = placed_landmarks(scene) if scene_io.landmark_collection(scene) is not None else None
    settings = getattr(scene, "facsplus", None)
    start = end = None
    if settings is not None and settings.use_range:
        start, end = int(settings.start), int(settings.end)
        if end < start:
            raise scene_io.SceneError(f"frame range {start}..{end} is empty")
    return {"video_path": rec["path"], "landmarks": landmarks, "start": start, "end": end}


def make_job(inputs: dict) -> Job:
    from ..solver.pipeline import run_conversion

    return Job(run_conversion, inputs["video_path"], inputs["landmarks"], inputs["start"],
               inputs["end"])


def _reset_ui(scene, status: str = "") -> None:
    settings = getattr(scene, "facsplus", None)
    if settings is not None:
        settings.running = False
        settings.progress = 0.0
        settings.status = status


def kept_action_note(face) -> str | None:
    """Before FACS+ assigns its action to ``face``: what it does with the animator's own one."""
    action = scene_io.animators_action(face) if face is not None else None
    if action is None:
        return None
    return (f"FACS+: your action '{action.name}' is no longer assigned to {face.name}; "
            "it is kept in the file (fake user)")


def apply_result(context, result, operator=None) -> dict:
    """Main thread: write a finished conversion into the scene (replacing an earlier one)."""
    scene = context.scene
    face = scene_io.face_object(scene)
    note = kept_action_note(face)
    timings = scene_io.write_conversion(scene, result, face=face)
    status = f"{len(result.frames)} frames analysed, {result.frames_failed} failed"
    if result.ended_early:
        status += f"; the video stopped decoding after frame {int(result.frames[-1])}"
    _reset_ui(scene, status)
    if note is not None and operator is not None:
        operator.report({'WARNING'}, note)
    return timings


def cancel_job(context, job: Job | None, timeout: float = 2.0) -> None:
    """Main thread: stop the worker and leave the scene exactly as before the run."""
    if job is not None:
        job.cancel()
        job.wait(timeout)
    _reset_ui(context.scene, "cancelled")


class FACSPLUS_OT_analyze(bpy.types.Operator):
    """Analyze the video: track the face, recover the 36 muscle actuations per frame and key them
    on the face (progress in the FACS+ panel; ESC cancels)"""

    bl_idname = "facsplus.analyze"
    bl_label = "Analyze"
    bl_options = {'REGISTER', 'UNDO'}

    _job = None   # the worker (facsplus_addon.worker.Job) while the modal run lasts
    _timer = None

    @classmethod
    def poll(cls, context):
        settings = getattr(context.scene, "facsplus", None)
        return settings is None or not settings.running

    @reports_errors
    def execute(self, context):
        from ..solver.pipeline import run_conversion

        inputs = conversion_inputs(context.scene)
        result = run_conversion(inputs["video_path"], inputs["landmarks"], inputs["start"],
                                inputs["end"])
        apply_result(context, result, self)
        self.report({'INFO'}, f"FACS+: {len(result.frames)} frames analysed")
        return {'FINISHED'}

    @reports_errors
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        self._job = make_job(conversion_inputs(context.scene)).start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0.0, 1.0)
        settings = context.scene.facsplus
        settings.running, settings.progress, settings.status = True, 0.0, self._job.status_text()
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def _finish(self, context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        tag_redraw(context)

    def cancel(self, context):
        """Blender ends the modal run itself (file load, window closed): stop the worker too."""
        cancel_job(context, self._job)
        self._finish(context)

    def modal(self, context, event):
        job = self._job
        if event.type == 'ESC' and event.value == 'PRESS':
            cancel_job(context, job)
            self._finish(context)
            self.report({'WARNING'}, "FACS+: analysis cancelled; the scene is unchanged")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        settings = context.scene.facsplus
        settings.progress, settings.status = job.fraction, job.status_text()
        context.window_manager.progress_update(job.fraction)
        tag_redraw(context)
        outcome = job.poll()
        if outcome is None:
            return {'PASS_THROUGH'}
        self._finish(context)
        status, value = outcome
        if status == "ok":
            try:
                apply_result(context, value, self)
            except Exception as exc:  # noqa: BLE001 - never leave a modal run half-finished
                if not isinstance(exc, user_errors()):
                    traceback.print_exc()
                _reset_ui(context.scene, one_line(exc))
                self.report({'ERROR'}, f"FACS+: {one_line(exc)}")
                return {'CANCELLED'}
            self.report({'INFO'}, f"FACS+: {len(value.frames)} frames analysed")
            return {'FINISHED'}
        if status == "cancelled":
            _reset_ui(context.scene, "cancelled")
            return {'CANCELLED'}
        if not isinstance(value, user_errors()):
            print(job.traceback)
        _reset_ui(context.scene, one_line(value))
        self.report({'ERROR'}, f"FACS+: {one_line(value)}")
        return {'CANCELLED'}


class FACSPLUS_OT_load_result(bpy.types.Operator, ImportHelper):
    """Apply a FACS+ result (.npz from --result, or the .csv) from a shell run to the scene's face"""

    bl_idname = "facsplus.load_result"
    bl_label = "Load FACS+ Result"
    bl_options = {'REGISTER', 'UNDO'}

    filter_glob: bpy.props.StringProperty(default="*.npz;*.csv", options={'HIDDEN'})

    @reports_errors
    def execute(self, context):
        from ..solver.pipeline import load_result

        rec = scene_io.video_record(context.scene)
        # a CSV holds no mesh: with the video's size the face is refitted from its neutral row
        size = (rec["width"], rec["height"]) if rec is not None else None
        result = load_result(self.filepath, image_size=size)
        apply_result(context, result, self)
        self.report({'INFO'}, f"FACS+: {len(result.frames)} frames from "
                              f"{bpy.path.basename(self.filepath)}")
        return {'FINISHED'}


class FACSPLUS_OT_recognize(bpy.types.Operator):
    """Find the expression events in the face's result, rank the expression classes (thesis ch. 7)
    and mark their phases on the timeline, with the fitted phase curves in the Graph Editor"""

    bl_idname = "facsplus.recognize"
    bl_label = "Recognize Expressions"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        from ..solver import analysis, recognition

        scene = context.scene
        face = scene_io.require_face(scene)
        frames, actuations, timestamps = scene_io.result_series(scene, face)
        series = recognition.ResultSeries(actuations=actuations, frames=frames,
                                          timestamps=timestamps, metadata={})
        recs = recognition.recognise(series)
        markers = recognition.timeline_markers(recs, frames)
        fitted = [analysis.fitted_curves(actuations, timestamps, r.event) for r in recs]
        scene_io.write_recognition(scene, face, recs, markers, fitted)
        if not recs:
            self.report({'INFO'}, f"FACS+: {recognition.NO_EVENT_MESSAGE}")
        else:
            self.report({'INFO'}, "FACS+: " + "; ".join(
                f"{r.label} {r.ranking[0][1]:.2f} (frames {r.start_frame}–{r.end_frame})"
                for r in recs))
        return {'FINISHED'}


class FACSPLUS_OT_clear_result(bpy.types.Operator):
    """Remove the FACS+ result (keys, markers, recognition) and return the face to its fit"""

    bl_idname = "facsplus.clear_result"
    bl_label = "Clear Result"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return scene_io.RESULT_RECORD in context.scene

    @reports_errors
    def execute(self, context):
        scene_io.clear_result(context.scene)
        self.report({'INFO'}, "FACS+: result removed")
        return {'FINISHED'}


CLASSES = (FACSPLUS_OT_analyze, FACSPLUS_OT_load_result, FACSPLUS_OT_recognize,
           FACSPLUS_OT_clear_result)
