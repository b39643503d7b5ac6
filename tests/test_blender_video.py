"""Import Video in bpy: clip, movie + sound strips, ortho camera, rate/range/size, bad input.

Clips are generated here (OpenCV mp4v of the astronaut photo drifting; a sound track muxed in by
Blender's own FFmpeg output), never read from ../shared.
"""
from __future__ import annotations

import importlib
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import media

W, H, N, FPS = 320, 240, 12, 25.0


def scene_io(addon):
    return importlib.import_module(addon.__name__ + ".facsplus_addon.scene")


@pytest.fixture(scope="module")
def media_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("blender_video")
    media.write_clip(d / "face.mp4", media.textured_frames(N, (W, H)), fps=FPS)
    media.write_clip(d / "ntsc.mp4", media.textured_frames(6, (W, H)), fps=30000 / 1001)
    media.write_clip(d / "other.mp4", media.textured_frames(8, (160, 120)), fps=10.0)
    cv2.imwrite(str(d / "still.png"), media.textured_frames(1, (W, H))[0])
    # the same PNG bytes under a video name: the probe must look at the content, not the suffix
    (d / "still_as_video.mp4").write_bytes((d / "still.png").read_bytes())
    (d / "notes.txt").write_text("this is not a video\n")
    (d / "empty.mp4").write_bytes(b"")
    media.truncated_copy(d / "face.mp4", d / "truncated.mp4", 0.3)
    w = cv2.VideoWriter(str(d / "zero_frames.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (W, H))
    w.release()
    w = cv2.VideoWriter(str(d / "one_frame.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (W, H))
    w.write(media.textured_frames(1, (W, H))[0])
    w.release()
    return d


@pytest.fixture(scope="module")
def clip_with_sound(media_dir, addon):
    """An mp4 with an AAC track: Blender's VSE renders the clip plus a generated tone."""
    import aud
    import bpy

    wav = media_dir / "tone.wav"
    aud.Sound.sine(440, 48000).limit(0, N / FPS).volume(0.2).write(
        str(wav), rate=48000, channels=aud.CHANNELS_MONO, format=aud.FORMAT_S16,
        container=aud.CONTAINER_WAV, codec=aud.CODEC_PCM)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    sc = bpy.context.scene
    se = sc.sequence_editor_create()
    se.strips.new_movie(name="m", filepath=str(media_dir / "face.mp4"), channel=1, frame_start=1)
    se.strips.new_sound(name="s", filepath=str(wav), channel=2, frame_start=1)
    sc.frame_start, sc.frame_end = 1, N
    sc.render.fps, sc.render.fps_base = int(FPS), 1.0
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
    sc.render.use_sequencer = True
    r = sc.render
    r.image_settings.media_type = 'VIDEO'
    r.image_settings.file_format = 'FFMPEG'
    r.ffmpeg.format, r.ffmpeg.codec, r.ffmpeg.audio_codec = 'MPEG4', 'H264', 'AAC'
    r.filepath = str(media_dir / "voice_")
    bpy.ops.render.render(animation=True)
    out = next(media_dir.glob("voice_*.mp4"))
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    return out


def files_state(folder: Path) -> dict:
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def test_import_video_builds_clip_strip_camera_and_rate(empty_scene, addon, media_dir):
    import bpy

    sio = scene_io(addon)
    path = media_dir / "face.mp4"
    assert bpy.ops.facsplus.import_video(filepath=str(path)) == {'FINISHED'}
    sc = bpy.context.scene
    # frame mapping: video frame i is scene frame i + 1, the range covers every frame
    assert (sc.frame_start, sc.frame_end, sc.frame_current) == (1, N, 1)
    assert sc.render.fps / sc.render.fps_base == pytest.approx(FPS)
    assert (sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage) == (W, H, 100)
    assert not sc.render.use_sequencer, "F12 renders the face, not the movie strip"
    clips = sio.tagged("clip", "movieclips")
    assert len(clips) == 1 and sc.active_clip == clips[0]
    assert tuple(clips[0].size) == (W, H) and clips[0].frame_start == 1
    strips = {s.name: s for s in sc.sequence_editor.strips_all}
    assert set(strips) == {sio.VIDEO_STRIP}, "a silent clip gets no sound strip"
    movie = strips[sio.VIDEO_STRIP]
    assert movie.type == 'MOVIE' and movie.frame_final_start == 1
    assert movie.frame_final_duration == N
    assert os.path.samefile(bpy.path.abspath(movie.filepath), path)
    cam = sc.camera
    assert cam is not None and cam.data.type == 'ORTHO'
    assert cam.data.ortho_scale == pytest.approx(sio.PX * max(W, H))
    bg = cam.data.background_images
    assert cam.data.show_background_images and len(bg) == 1
    assert bg[0].source == 'MOVIE_CLIP' and bg[0].clip == clips[0]
    rec = sio.video_record(sc)
    assert (rec["width"], rec["height"], rec["frames"]) == (W, H, N)


def test_camera_maps_pixels_exactly(empty_scene, addon, media_dir):
    """Module docstring's contract: world (PX x, *, -PX y) projects to pixel (x, y)."""
    import bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(media_dir / "face.mp4"))
    sc = bpy.context.scene
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-0.5, W - 0.5, 20), rng.uniform(-0.5, H - 0.5, 20)]
    for (x, y), depth in zip(pts, rng.uniform(-1, 1, 20)):
        co = world_to_camera_view(sc, sc.camera, Vector(sio.pixel_to_world((x, y), depth)))
        assert co.x * W - 0.5 == pytest.approx(x, abs=1e-3)
        assert (1 - co.y) * H - 0.5 == pytest.approx(y, abs=1e-3)
        assert 0 < co.z < sc.camera.data.clip_end - sc.camera.data.clip_start


def test_fractional_rate_uses_fps_base(empty_scene, addon, media_dir):
    import bpy

    bpy.ops.facsplus.import_video(filepath=str(media_dir / "ntsc.mp4"))
    r = bpy.context.scene.render
    assert r.fps == 30 and r.fps / r.fps_base == pytest.approx(30000 / 1001, rel=1e-5)


def test_sound_track_becomes_sound_strip(empty_scene, addon, clip_with_sound):
    import bpy

    sio = scene_io(addon)
    assert bpy.ops.facsplus.import_video(filepath=str(clip_with_sound)) == {'FINISHED'}
    strips = {s.name: s for s in bpy.context.scene.sequence_editor.strips_all}
    assert set(strips) == {sio.VIDEO_STRIP, sio.SOUND_STRIP}
    sound = strips[sio.SOUND_STRIP]
    assert sound.type == 'SOUND' and sound.frame_final_start == 1 and sound.channel == 2
    assert sound.frame_final_duration >= N - 1


def test_reimport_replaces_the_earlier_video(empty_scene, addon, media_dir, clip_with_sound):
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(clip_with_sound))
    bpy.ops.facsplus.import_video(filepath=str(media_dir / "other.mp4"))
    sc = bpy.context.scene
    assert len(bpy.data.movieclips) == 1 and len(bpy.data.cameras) == 1
    assert len(bpy.data.sounds) == 0 and len(sc.sequence_editor.strips_all) == 1
    assert (sc.render.resolution_x, sc.render.resolution_y, sc.frame_end) == (160, 120, 8)
    assert sc.camera.data.ortho_scale == pytest.approx(sio.PX * 160)


BAD_VIDEOS = {
    "missing.mp4": "no such file",
    "notes.txt": "not a readable video",
    "empty.mp4": "empty file",
    "truncated.mp4": "not a readable video",
    "zero_frames.mp4": "not a readable video",
    "one_frame.mp4": "fewer than two decodable frames",
    "still.png": "still image",
    "still_as_video.mp4": "still image",
}


@pytest.mark.parametrize("name", sorted(BAD_VIDEOS))
def test_bad_video_reports_one_line_and_changes_nothing(empty_scene, addon, media_dir, name):
    import bpy

    sio = scene_io(addon)
    # start from a scene that already shows a good video: a failed import must not remove it
    bpy.ops.facsplus.import_video(filepath=str(media_dir / "other.mp4"))
    bpy.ops.ed.undo_push(message="before bad import")
    before, files = sio.scene_state(), files_state(media_dir)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.facsplus.import_video(filepath=str(media_dir / name))
    message = str(err.value).strip()
    assert BAD_VIDEOS[name] in message and "\n" not in message, message
    assert message.startswith("Error: FACS+: ")
    assert sio.scene_state() == before
    assert files_state(media_dir) == files


def test_failure_half_way_rolls_back(empty_scene, addon, media_dir, monkeypatch):
    """all_or_nothing: an unexpected error after the new clip and strips exist removes them and
    leaves the earlier video exactly as it was."""
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(media_dir / "other.mp4"))
    before = sio.scene_state()

    def boom(*a, **k):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(sio, "ensure_camera", boom)
    with pytest.raises(RuntimeError, match="disk on fire"):
        sio.import_video(bpy.context.scene, str(media_dir / "face.mp4"))
    assert sio.scene_state() == before


def test_each_import_is_one_undo_step(empty_scene, addon, media_dir):
    """The operators carry bl_options UNDO: ed.undo steps back exactly one import.

    (A button in the UI pushes the undo step itself; from Python that is the ``undo=True``
    positional argument of ``bpy.ops`` — without it the bpy module pushes nothing.)"""
    import bpy

    sio = scene_io(addon)
    bpy.ops.ed.undo_push(message="empty")
    empty = sio.scene_state()
    bpy.ops.facsplus.import_video('EXEC_DEFAULT', True, filepath=str(media_dir / "other.mp4"))
    first = sio.scene_state()
    bpy.ops.facsplus.import_video('EXEC_DEFAULT', True, filepath=str(media_dir / "face.mp4"))
    assert sio.scene_state() != first
    bpy.ops.ed.undo()
    assert sio.scene_state() == first
    bpy.ops.ed.undo()
    assert sio.scene_state() == empty


def test_portrait_take_imports_as_blender_shows_it(empty_scene, addon, media_dir, tmp_path):
    """A take with a 90° display rotation (a phone's portrait video): Blender's clip, the scene's
    size and the frames the analysis decodes all agree, and the pixels match Blender's decoder."""
    import bpy

    from solver.video import read_frames

    rot = media.rotated_copy(media_dir / "face.mp4", tmp_path / "portrait.mp4")
    assert bpy.ops.facsplus.import_video(filepath=str(rot)) == {'FINISHED'}
    sc = bpy.context.scene
    clip = scene_io(addon).tagged("clip", "movieclips")[0]
    assert tuple(clip.size) == (H, W)
    assert (sc.render.resolution_x, sc.render.resolution_y) == (H, W)
    rec = scene_io(addon).video_record(sc)
    assert (rec["width"], rec["height"]) == (H, W)
    img = bpy.data.images.load(str(rot))        # Blender's own decode of the first frame
    w, h = img.size
    blender = np.array(img.pixels[:], np.float32).reshape(h, w, 4)[::-1, :, :3] * 255
    bpy.data.images.remove(img)
    ours = next(read_frames(rot))[2][:, :, ::-1].astype(np.float32)
    assert ours.shape == blender.shape == (W, H, 3) and clip.frame_duration == N
    assert np.abs(ours - blender).mean() < 4.0


def test_scene_frame_shows_video_frame_minus_one(empty_scene, addon, tmp_path):
    """DESIGN.md's frame mapping end to end: Blender's own decoder, rendering the movie strip at
    scene frame f, shows the frame OpenCV numbers f - 1 (a moving bar encodes the index)."""
    import bpy

    frames = []
    for i in range(10):
        img = np.full((H, W, 3), 40, np.uint8)
        cv2.rectangle(img, (10 + 28 * i, 60), (30 + 28 * i, 180), (255, 255, 255), -1)
        frames.append(img)
    clip = media.write_clip(tmp_path / "bar.mp4", frames, fps=FPS)
    bpy.ops.facsplus.import_video(filepath=str(clip))
    sc = bpy.context.scene
    sc.render.use_sequencer = True
    sc.view_settings.view_transform = 'Standard'
    sc.render.image_settings.file_format = 'PNG'
    for scene_frame in (1, 4, 10):
        sc.frame_set(scene_frame)
        sc.render.filepath = str(tmp_path / f"f{scene_frame}.png")
        bpy.ops.render.render(write_still=True)
        shown = cv2.imread(sc.render.filepath, cv2.IMREAD_GRAYSCALE)
        x = np.flatnonzero(shown[120] > 150)
        video_frame = round((x.mean() - 20) / 28)
        assert video_frame == scene_frame - 1


def test_importing_in_one_scene_keeps_another_scenes_video(empty_scene, addon, media_dir):
    import bpy

    sio = scene_io(addon)
    shot_a = bpy.context.scene
    bpy.ops.facsplus.import_video(filepath=str(media_dir / "face.mp4"))
    clip_a = shot_a.active_clip
    shot_b = bpy.data.scenes.new("Shot B")
    bpy.context.window.scene = shot_b
    assert bpy.ops.facsplus.import_video(filepath=str(media_dir / "other.mp4")) == {'FINISHED'}
    assert shot_a.active_clip == clip_a and sio.scene_clips(shot_a) == [clip_a]
    assert shot_b.active_clip != clip_a and len(bpy.data.movieclips) == 2
    sio.remove_video(shot_b)                 # removes only B's clip
    assert list(bpy.data.movieclips) == [clip_a] and shot_a.active_clip == clip_a


def test_a_moved_video_strip_is_reported_not_misread(empty_scene, addon, media_dir):
    """Video frame i is scene frame i + 1 (DESIGN.md): a strip moved along the timeline would
    have FACS+ read and key other frames than the animator sees, so the steps say so instead."""
    import bpy

    sio = scene_io(addon)
    bpy.ops.facsplus.import_video(filepath=str(media_dir / "face.mp4"))
    sc = bpy.context.scene
    sc.sequence_editor.strips_all[sio.VIDEO_STRIP].frame_start = 101
    sc.frame_current = 101
    before = sio.scene_state()
    for op in ("place_landmarks", "analyze"):
        with pytest.raises(RuntimeError, match="video strip starts on scene frame 101: .*move it "
                                               "back to frame 1"):
            getattr(bpy.ops.facsplus, op)()
    assert sio.scene_state() == before
    sc.sequence_editor.strips_all[sio.VIDEO_STRIP].frame_start = 1
    sc.active_clip.frame_start = 5
    with pytest.raises(RuntimeError, match="movie clip starts on scene frame 5"):
        bpy.ops.facsplus.place_landmarks()


def test_a_project_folder_moved_with_its_video_still_finds_it(empty_scene, addon, media_dir,
                                                              tmp_path):
    """The .blend stores the clip relative to itself; the FACS+ record's absolute path is then
    stale, and the clip's resolved file is the video."""
    import shutil

    import bpy

    sio = scene_io(addon)
    project = tmp_path / "projA"
    project.mkdir()
    shutil.copy(media_dir / "face.mp4", project / "take.mp4")
    bpy.ops.facsplus.import_video(filepath=str(project / "take.mp4"))
    bpy.ops.wm.save_as_mainfile(filepath=str(project / "shot.blend"), relative_remap=True)
    assert bpy.context.scene.active_clip.filepath.startswith("//")
    shutil.move(project, tmp_path / "projB")
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "projB" / "shot.blend"))
    assert sio.video_record()["path"] == str(tmp_path / "projB" / "take.mp4")
    assert bpy.ops.facsplus.place_landmarks() == {'FINISHED'}
