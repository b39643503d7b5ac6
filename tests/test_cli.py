"""Command-line contract (DESIGN.md "Command line"): arguments, exit codes, one-line errors, no leftovers."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from media import textured_frames, truncated_copy, write_clip
from solver.actuators import LANDMARK_NAMES

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from run_cli import load_package  # noqa: E402


@pytest.fixture(scope="module")
def main():
    load_package(ROOT)
    from facsplus import cli as module

    return module.main


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_clip(tmp_path_factory.mktemp("cli") / "take.mp4", textured_frames(8), fps=25)


def run(main, capfd, *argv):
    code = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_version_and_help(main, capfd):
    code, out, _ = run(main, capfd, "--version")
    assert code == 0 and out.startswith("facsplus 0.")
    code, out, _ = run(main, capfd, "convert", "--help")
    assert code == 0 and "--landmarks" in out and "--out-dir" in out


@pytest.mark.parametrize("argv", [[], ["convert"], ["frobnicate"], ["convert", "x.mp4", "--start", "q"]])
def test_usage_errors_exit_2(main, capfd, argv):
    code, _, err = run(main, capfd, *argv)
    assert code == 2
    if argv:
        one_line(err)


def test_an_output_is_required(main, capfd, clip):
    code, _, err = run(main, capfd, "convert", clip)
    assert code == 2 and "no output requested" in one_line(err)


def test_several_videos_need_out_dir(main, capfd, clip, tmp_path):
    code, _, err = run(main, capfd, "convert", clip, clip, "--csv", tmp_path / "a.csv")
    assert code == 2 and "--out-dir" in one_line(err)


def _bad_inputs(tmp: Path, clip: Path) -> dict[str, Path]:
    import cv2

    text = tmp / "notes.mp4"
    text.write_text("this is not a video\n" * 40)
    empty = tmp / "empty.mp4"
    empty.write_bytes(b"")
    image = tmp / "still.png"
    cv2.imwrite(str(image), textured_frames(1)[0])
    return {"missing": tmp / "nope.mp4", "text": text, "empty": empty,
            "truncated": truncated_copy(clip, tmp / "cut.mp4"), "image": image}


@pytest.mark.parametrize("kind", ["missing", "text", "empty", "truncated", "image"])
def test_unreadable_input_exit_3_and_nothing_written(main, capfd, clip, tmp_path, kind):
    video = _bad_inputs(tmp_path, clip)[kind]
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = run(main, capfd, "convert", video, "--csv", out / "a.csv", "--json", out / "a.json")
    assert code == 3, err
    one_line(err)
    assert list(out.iterdir()) == []


def _landmarks(tmp: Path, mutate=None, size=(160, 120)) -> Path:
    pts = {n: [40.0 + 5 * i, 30.0 + 4 * (i % 6)] for i, n in enumerate(LANDMARK_NAMES)}
    data = {"frame": 0, "image_size": list(size), "points": pts}
    if mutate:
        mutate(data)
    path = tmp / "take.landmarks.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d["points"].pop("chin"), "missing landmark chin"),
    (lambda d: d["points"].__setitem__("chin", [500, 10]), "chin"),
    (lambda d: d.__setitem__("image_size", [640, 360]), "does not match"),
])
def test_bad_landmarks_exit_2(main, capfd, clip, tmp_path, mutate, needle):
    code, _, err = run(main, capfd, "convert", clip, "--landmarks", _landmarks(tmp_path, mutate),
                       "--csv", tmp_path / "a.csv")
    assert code == 2 and needle in one_line(err)
    assert not (tmp_path / "a.csv").exists()


@pytest.mark.parametrize("flag", ["--start", "--end"])
def test_a_negative_frame_is_a_usage_error(main, capfd, clip, tmp_path, flag):
    code, _, err = run(main, capfd, "convert", clip, flag, "-5", "--csv", tmp_path / "a.csv")
    assert code == 2 and f"{flag} -5: frames are numbered from 0" in one_line(err)
    assert not list(tmp_path.iterdir())


def test_landmarks_past_the_last_frame(main, capfd, clip, tmp_path):
    late = _landmarks(tmp_path, lambda d: d.__setitem__("frame", 500))
    code, _, err = run(main, capfd, "convert", clip, "--landmarks", late, "--csv", tmp_path / "a.csv")
    assert code == 2 and ("landmarks are placed on frame 500, past the video's last frame 7"
                          in one_line(err))
    assert not (tmp_path / "a.csv").exists()


def test_malformed_and_missing_landmark_files(main, capfd, clip, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{ nope")
    code, _, err = run(main, capfd, "convert", clip, "--landmarks", bad, "--csv", tmp_path / "a.csv")
    assert code == 2 and "not valid JSON" in one_line(err)
    code, _, err = run(main, capfd, "convert", clip, "--landmarks", tmp_path / "none.json",
                       "--csv", tmp_path / "a.csv")
    assert code == 3 and "no such landmarks file" in one_line(err)


def test_unwritable_output_exit_5(main, capfd, clip, tmp_path):
    code, _, err = run(main, capfd, "convert", clip, "--landmarks", _landmarks(tmp_path),
                       "--csv", tmp_path / "no_such_dir" / "a.csv")
    assert code == 5, err
    line = one_line(err)    # it names the file asked for, not the hidden temporary beside it
    assert str(tmp_path / "no_such_dir" / "a.csv") in line and ".tmp" not in line
    (tmp_path / "a_folder.csv").mkdir()
    code, _, err = run(main, capfd, "convert", clip, "--landmarks", _landmarks(tmp_path),
                       "--csv", tmp_path / "a_folder.csv", "--json", tmp_path / "a.json")
    line = one_line(err)
    assert code == 5 and f"{tmp_path / 'a_folder.csv'}: it is a folder" in line
    assert not (tmp_path / "a.json").exists() and sorted(p.name for p in tmp_path.iterdir()) == [
        "a_folder.csv", "take.landmarks.json"]
    code, _, err = run(main, capfd, "convert", clip, "--out-dir", tmp_path / "missing_dir")
    assert code == 5 and "does not exist" in one_line(err)


def test_shell_entry_point_runs_the_same_code():
    proc = subprocess.run([str(ROOT / "facsplus"), "--version"], capture_output=True, text=True,
                          env={"FACSPLUS_PYTHON": sys.executable, "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0 and proc.stdout.startswith("facsplus 0.")


def test_a_batch_goes_on_past_a_video_that_fails(main, capfd, clip, tmp_path):
    import shutil

    good = tmp_path / "in"
    good.mkdir()
    shutil.copy(clip, good / "first.mp4")
    shutil.copy(clip, good / "third.mp4")
    (good / "second.mp4").write_text("not a video\n" * 20)
    for name in ("first", "third"):
        _landmarks(good, None).rename(good / f"{name}.landmarks.json")
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = run(main, capfd, "convert", good / "first.mp4", good / "second.mp4",
                       good / "third.mp4", "--out-dir", out, "--quiet")
    assert code == 3
    assert one_line(err) == f"facsplus: not a readable video: {good / 'second.mp4'}"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{stem}.{ext}" for stem in ("first", "third") for ext in ("blend", "csv", "json", "npz"))


def test_a_batch_whose_outputs_would_collide_is_refused(main, capfd, clip, tmp_path):
    import shutil

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        shutil.copy(clip, tmp_path / d / "take.mp4")
    code, _, err = run(main, capfd, "convert", tmp_path / "a" / "take.mp4",
                       tmp_path / "b" / "take.mp4", "--out-dir", tmp_path)
    assert code == 2 and "several videos named take.*" in one_line(err)


@pytest.mark.parametrize("value", ["abc", "0", "-3"])
def test_a_bad_thread_count_is_a_usage_error(main, capfd, clip, tmp_path, monkeypatch, value):
    monkeypatch.setenv("FACSPLUS_THREADS", value)
    code, _, err = run(main, capfd, "convert", clip, "--csv", tmp_path / "a.csv")
    assert code == 2 and "FACSPLUS_THREADS" in one_line(err)
