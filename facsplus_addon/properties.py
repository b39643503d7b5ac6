# SPDX-License-Identifier: GPL-3.0-or-later
"""FACS+ settings: the scene's UI state (``Scene.facsplus``) and the extension preferences.

Only UI state lives here.  What a scene *contains* (which clip, camera, face belong to FACS+) is
kept in plain ID properties by :mod:`.scene`, so the shell's ``facsplus convert`` can write a
.blend without the extension being registered.
"""
import os

import bpy

from ..solver.actuators import EXPRESSION_LIBRARY, EXPRESSION_NAMES

#: The extension's package (``bl_ext.<repo>.facsplus``): the preferences' ``bl_idname``.
ADDON_ID = __package__.rpartition(".")[0]


#: Static enum items (a callback's items must be kept alive by Python; a constant list is).
EXPRESSION_ITEMS = [(n, n.replace("_", " ").title(),
                     ", ".join(f"{m} {v:g}" for m, v in EXPRESSION_LIBRARY[n].items()))
                    for n in EXPRESSION_NAMES]


class FACSPLUS_PG_settings(bpy.types.PropertyGroup):
    expression: bpy.props.EnumProperty(name="Expression", items=EXPRESSION_ITEMS,
                                       description="FACS prototype of the expression library")
    expression_strength: bpy.props.FloatProperty(
        name="Strength", default=1.0, min=-0.5, max=1.5, subtype='FACTOR',
        description="Scale of the expression's actuations (1 = the library's values)")
    n_modes: bpy.props.IntProperty(
        name="Modes", default=0, min=0, max=80,
        description="Also bake the first K modal shapes (Eq. 6.4) as mode.<k> shape keys")
    use_range: bpy.props.BoolProperty(
        name="Frame Range", default=False,
        description="Analyze only video frames Start..End (default: landmark frame to the end)")
    start: bpy.props.IntProperty(name="Start", default=0, min=0,
                                 description="First video frame to report (0-based)")
    end: bpy.props.IntProperty(name="End", default=0, min=0,
                               description="Last video frame to analyze, inclusive (0-based)")
    # The state of a run in progress.  A .blend saved during a run stores it like any scene
    # property (SKIP_SAVE concerns operator presets only); ``reset_run_state`` clears it on load.
    progress: bpy.props.FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0,
                                      subtype='FACTOR')
    status: bpy.props.StringProperty(name="Status", default="")
    running: bpy.props.BoolProperty(name="Running", default=False)


@bpy.app.handlers.persistent
def reset_run_state(*_args) -> None:
    """``load_post``: no analysis runs in a file just opened, whatever state it was saved in."""
    for scene in bpy.data.scenes:
        settings = getattr(scene, "facsplus", None)
        if settings is not None and settings.running:
            settings.running, settings.progress, settings.status = False, 0.0, ""


def default_cache_dir() -> str:
    """The extension's own user folder (DESIGN.md "Cache")."""
    return bpy.utils.extension_path_user(ADDON_ID, path="cache", create=True)


def apply_preferences(prefs=None) -> None:
    """Point the solver's cache at the chosen folder; hand the worker threads and the analysis
    quality to the pipeline as its defaults (``$FACSPLUS_THREADS`` / ``$FACSPLUS_QUALITY``, when
    set in the environment, still win, as ``$FACSPLUS_CACHE_DIR`` does)."""
    from ..solver import cache, pipeline

    if prefs is None:
        addon = bpy.context.preferences.addons.get(ADDON_ID)
        prefs = addon.preferences if addon is not None else None
    folder = _absolute_folder(prefs.cache_dir) if prefs is not None and prefs.cache_dir else ""
    try:
        cache.set_default_cache_dir(folder or default_cache_dir())
    except Exception:  # no user folder (e.g. a read-only install): fall back to ~/.cache
        cache.set_default_cache_dir(folder or None)
    if prefs is not None:
        pipeline.set_preferences(quality=prefs.quality, threads=int(prefs.threads))


def _absolute_folder(path: str) -> str:
    """A preference is no file's: ``~`` and a relative (or blend-relative ``//``) folder are made
    absolute once, so the cache does not move with the working directory or the open file."""
    path = os.path.expanduser(path)
    if path.startswith("//"):
        path = bpy.path.abspath(path)       # the open .blend's folder, or relative if unsaved
    return os.path.abspath(path)


def _update(self, context):
    if self.cache_dir and self.cache_dir != _absolute_folder(self.cache_dir):
        self.cache_dir = _absolute_folder(self.cache_dir)     # (runs this update once more)
        return
    apply_preferences(self)


class FACSPLUS_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    cache_dir: bpy.props.StringProperty(
        name="Cache Folder", subtype='DIR_PATH', default="", update=_update,
        description="Where FEM matrices, modal bases and Riccati solutions are cached "
                    "(empty: the extension's user folder; $FACSPLUS_CACHE_DIR overrides both)")
    threads: bpy.props.IntProperty(
        name="Worker Threads", default=min(2, os.cpu_count() or 1), min=1,
        max=max(1, os.cpu_count() or 1), update=_update,
        description="OpenCV threads outside the tracking loop (automatic placement); the loop "
                    "runs on one thread and the video decodes beside it")
    quality: bpy.props.EnumProperty(
        name="Analysis Quality", default="fast", update=_update,
        items=[("fast", "Fast", "One analysis-by-synthesis pass a frame; faces analysed at up to "
                "200 px (40–65 frames/s on two cores, by machine)"),
               ("accurate", "Accurate", "Up to four passes a frame; faces analysed at up to 320 px "
                "(about 11 times slower, more precise on small or fast local motions)")],
        description="Speed against precision of Analyze ($FACSPLUS_QUALITY overrides it)")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "cache_dir")
        if not self.cache_dir:
            col.label(text=f"Default: {default_cache_dir()}", icon='INFO')
        if os.environ.get("FACSPLUS_CACHE_DIR"):
            col.label(text=f"Overridden by $FACSPLUS_CACHE_DIR = {os.environ['FACSPLUS_CACHE_DIR']}",
                      icon='ERROR')
        for prop, var in (("threads", "FACSPLUS_THREADS"), ("quality", "FACSPLUS_QUALITY")):
            col.prop(self, prop)
            if os.environ.get(var):
                col.label(text=f"Overridden by ${var} = {os.environ[var]}", icon='ERROR')


CLASSES = (FACSPLUS_PG_settings, FACSPLUS_AP_preferences)


def register():
    bpy.types.Scene.facsplus = bpy.props.PointerProperty(type=FACSPLUS_PG_settings)
    if reset_run_state not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(reset_run_state)
    apply_preferences()


def unregister():
    from ..solver import pipeline

    if reset_run_state in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(reset_run_state)
    pipeline.clear_preferences()
    del bpy.types.Scene.facsplus
