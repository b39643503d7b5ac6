import numpy as np
import pytest

from media import rotated_copy, textured_frames, truncated_copy, write_clip
from solver.video import VideoError, probe_video, read_frames


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_clip(tmp_path_factory.mktemp("v") / "face.mp4", textured_frames(12), fps=25)


def test_probe_reports_size_rate_and_count(clip):
    info = probe_video(clip)
    assert (info.width, info.height, info.fps, info.frames) == (160, 120, 25.0, 12)


def test_read_frames_indices_and_timestamps(clip):
    got = list(read_frames(clip, start=3, end=7))
    assert [i for i, _, _ in got] == [3, 4, 5, 6, 7]
    np.testing.assert_allclose([t for _, t, _ in got], np.arange(3, 8) / 25.0, atol=1e-6)
    assert got[0][2].shape == (120, 160, 3)


def test_portrait_take_with_rotation_metadata_decodes_upright(clip, tmp_path):
    """A phone stores a portrait take landscape plus a display rotation; Blender shows it rotated,
    so the probe's size and the frames are rotated too (landmarks placed on the clip match)."""
    rot = rotated_copy(clip, tmp_path / "portrait.mp4")
    info = probe_video(rot)
    assert (info.width, info.height, info.frames) == (120, 160, 12)
    stored = [f for _, _, f in read_frames(clip)]
    shown = [f for _, _, f in read_frames(rot)]
    assert shown[0].shape == (160, 120, 3)
    err = [np.abs(shown[3].astype(int) - np.rot90(stored[3], k).astype(int)).mean() for k in (1, -1)]
    assert min(err) < 1.0 and max(err) > 10.0, err     # one of the two rotations, exactly


def test_read_frames_matches_sequential_decode(clip):
    every = {i: f for i, _, f in read_frames(clip)}
    assert len(every) == 12
    for i, _, f in read_frames(clip, start=5, end=5):
        assert np.array_equal(f, every[5])


def _write(path, data):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("make, message", [
    (lambda d: d / "missing.mp4", "no such file"),
    (lambda d: d, "is a folder"),
    (lambda d: _write(d / "empty.mp4", b""), "empty file"),
    (lambda d: _write(d / "notes.mp4", b"hello, not a video\n" * 50), "not a readable video"),
])
def test_bad_files_are_rejected_with_one_line(tmp_path, make, message):
    with pytest.raises(VideoError, match=message) as err:
        probe_video(make(tmp_path))
    assert "\n" not in str(err.value)


def test_image_given_as_video(tmp_path):
    import cv2

    for name in ("still.png", "still.mp4"):  # a PNG renamed .mp4 is still an image
        path = tmp_path / name
        ok, buf = cv2.imencode(".png", textured_frames(1)[0])
        path.write_bytes(buf.tobytes())
        with pytest.raises(VideoError, match="still image"):
            probe_video(path)


def test_truncated_video(clip, tmp_path):
    with pytest.raises(VideoError):
        probe_video(truncated_copy(clip, tmp_path / "cut.mp4"))


def test_single_frame_video(tmp_path):
    path = write_clip(tmp_path / "one.mp4", textured_frames(1))
    with pytest.raises(VideoError, match="fewer than two|not a readable"):
        probe_video(path)
