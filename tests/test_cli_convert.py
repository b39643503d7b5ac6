"""``facsplus convert`` end to end on a clip the test makes: outputs, ranges, batch, no face,
SIGINT, and the same handler registered in Blender (``blender --command facsplus``)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from media import write_clip
from solver.actuators import ACTUATOR_IDS, LANDMARK_NAMES
from solver.video import read_frames

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from run_cli import load_package  # noqa: E402

FPS = 25.0
N_FRAMES = 18


@pytest.fixture(scope="module")
def main():
    load_package(ROOT)
    from facsplus import cli

    return cli.main


@pytest.fixture(scope="module")
def smile_take(tmp_path_factory):
    """A smile rendered by the physical face on the astronaut photo, with its landmark file."""
    from solver import roundtrip
    from solver.facemodel import generic_face
    from solver.landmarks import LandmarkSet, save_landmarks
    from solver.physics import face_physics

    d = tmp_path_factory.mktemp("convert")
    model = generic_face()
    placement = roundtrip.place_face(model, roundtrip.ASTRONAUT_LANDMARKS, roundtrip.ASTRONAUT_SIZE)
    clip = roundtrip.make_clip("smile", roundtrip.astronaut_frame(), model, placement,
                               face_physics(model), FPS, frames=N_FRAMES, codec=False, head=False)
    video = write_clip(d / "take.mp4", [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in clip.frames], FPS)
    landmarks = d / "take.landmarks.json"
    save_landmarks(landmarks, LandmarkSet(0, roundtrip.ASTRONAUT_SIZE, dict(roundtrip.ASTRONAUT_LANDMARKS)))
    return video, landmarks, clip


def test_convert_writes_every_output(main, smile_take, tmp_path, capfd, monkeypatch):
    video, landmarks, clip = smile_take
    monkeypatch.delenv("FACSPLUS_QUALITY", raising=False)     # the default preset
    out = {k: tmp_path / f"take.{k}" for k in ("blend", "csv", "json", "npz")}
    code = main(["convert", str(video), "--landmarks", str(landmarks), "--out", str(out["blend"]),
                 "--csv", str(out["csv"]), "--json", str(out["json"]), "--result", str(out["npz"])])
    stdout, err = capfd.readouterr()
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in out.values())
    # stdout stays clean, and the last line names the files written, not Blender's temporary
    assert stdout == "" and ".tmp" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"facsplus: {Path(video).name}: wrote "), err
    assert all(str(p) in last for p in out.values()), last

    from solver.outputs import csv_header, read_csv

    cols = read_csv(out["csv"])
    assert list(cols) == csv_header()
    np.testing.assert_array_equal(cols["frame"], np.arange(N_FRAMES))
    np.testing.assert_allclose(cols["timestamp"], np.arange(N_FRAMES) / FPS, atol=1e-4)
    assert cols["success"].all()
    # the smile is there: lip-corner pullers rise well above their neutral level, brows stay quiet
    zyg = (cols["act_zygomatic_major_l"] + cols["act_zygomatic_major_r"]) / 2
    assert zyg[0] == 0.0 and zyg.max() > 0.3
    assert np.abs(cols["act_frontalis_medial_l"]).max() < 0.3 * zyg.max()

    meta = json.loads(out["json"].read_text())
    for key in ("facsplus_version", "blender_version", "model_hash", "video", "landmarks", "range",
                "parameters", "timings_s", "frames_failed", "clipped_actuations"):
        assert key in meta, key
    assert meta["video"]["frames"] == N_FRAMES and meta["range"] == [0, N_FRAMES - 1]
    assert set(meta["timings_s"]) == {"decode", "flow", "estimation", "keyframes", "save", "total"}
    assert meta["parameters"]["quality"] == "fast"

    with np.load(out["npz"]) as z:
        assert z["actuations"].shape == (N_FRAMES, len(ACTUATOR_IDS))
        assert z["landmarks_px"].shape == (N_FRAMES, len(LANDMARK_NAMES), 2)
        np.testing.assert_allclose(z["actuations"][:, ACTUATOR_IDS.index("zygomatic_major_l")],
                                   cols["act_zygomatic_major_l"], atol=1e-4)
        assert json.loads(str(z["metadata_json"]))["model_hash"] == meta["model_hash"]
        # The observed displacements: U a plus the measured residual in x and y, which the
        # conversion keeps (in half precision) rather than dropping.
        from solver.facemodel import generic_face
        from solver.physics import face_physics
        U = face_physics(generic_face()).U
        extra = z["displacements"] - (z["actuations"] @ U.T).reshape(N_FRAMES, -1, 3)
        assert np.abs(extra[..., 2]).max() < 1e-5 and np.abs(extra[0]).max() == 0.0
        assert 1e-3 < np.abs(extra[..., :2]).max() < 1.0


def test_range_and_start_rules(main, smile_take, tmp_path, capfd):
    video, landmarks, _ = smile_take
    csv = tmp_path / "r.csv"
    assert main(["convert", str(video), "--landmarks", str(landmarks), "--csv", str(csv),
                 "--start", "4", "--end", "9", "--quiet"]) == 0
    from solver.outputs import read_csv

    np.testing.assert_array_equal(read_csv(csv)["frame"], np.arange(4, 10))
    capfd.readouterr()
    moved = tmp_path / "late.landmarks.json"
    data = json.loads(Path(landmarks).read_text())
    data["frame"] = 3
    moved.write_text(json.dumps(data))
    assert main(["convert", str(video), "--landmarks", str(moved), "--csv", str(tmp_path / "e.csv"),
                 "--start", "1"]) == 2
    assert "before the landmark frame 3" in capfd.readouterr().err
    assert not (tmp_path / "e.csv").exists()


def test_a_video_cut_off_mid_stream_says_what_it_covers(main, smile_take, tmp_path, capfd):
    """A recording cut off mid-stream (its header still counts every frame; an AVI's frames
    decode until the data ends): the outputs cover what decoded and one line says so."""
    from media import truncated_copy
    from solver.outputs import read_csv

    _, landmarks, clip = smile_take
    whole = write_clip(tmp_path / "whole.avi", [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in clip.frames],
                       FPS, fourcc="MJPG")
    cut = truncated_copy(whole, tmp_path / "cut.avi", 0.6)
    decoded = sum(1 for _ in read_frames(cut))
    assert 2 <= decoded < N_FRAMES
    csv = tmp_path / "cut.csv"
    code = main(["convert", str(cut), "--landmarks", str(landmarks), "--csv", str(csv), "--quiet"])
    _, err = capfd.readouterr()
    assert code == 0, err
    np.testing.assert_array_equal(read_csv(csv)["frame"], np.arange(decoded))
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"after frame {decoded - 1}" in lines[0] and "cut.avi" in lines[0], err
    # a whole file says nothing
    code = main(["convert", str(whole), "--landmarks", str(landmarks), "--csv", str(csv), "--quiet"])
    assert code == 0 and capfd.readouterr()[1] == ""


def test_quality_presets_from_the_environment(main, smile_take, tmp_path, capfd, monkeypatch):
    video, landmarks, _ = smile_take
    from solver.outputs import read_csv

    import facsplus.solver.pipeline as shell_pipeline   # the package the command line runs

    monkeypatch.setenv("FACSPLUS_QUALITY", "fast")      # one pass; the 190 px face analysed at 160 px
    monkeypatch.setitem(shell_pipeline.QUALITY_PRESETS["fast"], "max_face_px", 160.0)
    csv, js = tmp_path / "f.csv", tmp_path / "f.json"
    assert main(["convert", str(video), "--landmarks", str(landmarks), "--csv", str(csv),
                 "--json", str(js), "--out", str(tmp_path / "f.blend"), "--quiet"]) == 0
    assert capfd.readouterr().err == ""         # --quiet: not even Blender's "Info: Saved ..."
    assert json.loads(js.read_text())["parameters"]["quality"] == "fast"
    cols = read_csv(csv)
    zyg = (cols["act_zygomatic_major_l"] + cols["act_zygomatic_major_r"]) / 2
    assert zyg.max() > 0.3 and np.abs(cols["act_frontalis_medial_l"]).max() < 0.3 * zyg.max()
    lm1 = np.array([[cols[f"lm_{n}_x"][1], cols[f"lm_{n}_y"][1]] for n in LANDMARK_NAMES])
    placed = json.loads(Path(landmarks).read_text())["points"]
    # the (still neutral) first tracked frame is reported in the video's pixels, not the working
    # resolution's (a 0.84 scale would put it tens of pixels off)
    assert np.abs(lm1 - np.array([placed[n] for n in LANDMARK_NAMES])).max() < 1.5
    capfd.readouterr()
    monkeypatch.setenv("FACSPLUS_QUALITY", "bogus")
    assert main(["convert", str(video), "--landmarks", str(landmarks), "--csv", str(tmp_path / "b.csv")]) == 2
    err = capfd.readouterr().err
    assert "unknown quality 'bogus'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "b.csv").exists()


def test_several_videos_use_landmarks_beside_them(main, smile_take, tmp_path, capfd):
    video, landmarks, _ = smile_take
    batch = tmp_path / "takes"
    batch.mkdir()
    for stem in ("a", "b"):
        (batch / f"{stem}.mp4").write_bytes(Path(video).read_bytes())
        (batch / f"{stem}.landmarks.json").write_text(Path(landmarks).read_text())
    out = tmp_path / "out"
    out.mkdir()
    code = main(["convert", str(batch / "a.mp4"), str(batch / "b.mp4"), "--out-dir", str(out),
                 "--end", "5", "--quiet"])
    assert code == 0, capfd.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"{s}.{e}" for s in "ab" for e in ("blend", "csv", "json", "npz"))


def test_automatic_placement_says_so_even_when_quiet(main, smile_take, tmp_path, capfd):
    video, _, _ = smile_take
    assert main(["convert", str(video), "--csv", str(tmp_path / "a.csv"), "--end", "3",
                 "--quiet"]) == 0
    lines = [l for l in capfd.readouterr().err.splitlines() if l.strip()]
    assert lines == ["facsplus: take.mp4: no landmarks given, placing the face automatically on "
                     "frame 0"]


def test_recognize_says_what_convert_would_when_it_converts(main, smile_take, capfd):
    video, _, _ = smile_take
    assert main(["recognize", str(video), "--json"]) == 0
    out, err = capfd.readouterr()
    assert "events" in json.loads(out)
    assert ("facsplus: take.mp4: no landmarks given, placing the face automatically on frame 0"
            in err.splitlines())


def test_no_face_without_landmarks_exit_4(main, tmp_path, capfd):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (120, 160, 3), dtype=np.uint8) for _ in range(4)]
    video = write_clip(tmp_path / "noise.mp4", frames)
    code = main(["convert", str(video), "--csv", str(tmp_path / "n.csv")])
    err = capfd.readouterr().err
    assert code == 4
    lines = [l for l in err.splitlines() if l.strip()]
    assert lines[-1].startswith("facsplus: noise.mp4: no face") and "Traceback" not in err
    assert not (tmp_path / "n.csv").exists()


def test_sigint_exits_130_and_leaves_nothing(smile_take, tmp_path):
    video, landmarks, _ = smile_take
    long_video = tmp_path / "long.mp4"
    frames = [f for _, _, f in read_frames(video)]
    write_clip(long_video, (frames + frames[::-1]) * 8, FPS)
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, FACSPLUS_PYTHON=sys.executable)
    # (as a terminal's Ctrl-C finds it: a test run started in the background, e.g. under nohup,
    # would hand the command an ignored SIGINT, which Python then keeps ignoring)
    proc = subprocess.Popen([str(ROOT / "facsplus"), "convert", str(long_video), "--landmarks",
                             str(landmarks), "--out", str(out / "l.blend"), "--csv", str(out / "l.csv")],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    seen = ""
    while time.time() < deadline:  # wait until frames are being analysed
        seen += os.read(proc.stderr.fileno(), 256).decode(errors="replace")
        if "frames/s" in seen:
            break
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=60)
    assert proc.returncode == 130, seen + rest
    assert "interrupted" in rest and "Traceback" not in rest
    assert list(out.iterdir()) == []


def test_registered_blender_command_writes_the_same_outputs(addon, main, smile_take, tmp_path, capfd):
    """``blender --command facsplus`` runs the handler registered by the enabled extension."""
    import bpy

    video, landmarks, _ = smile_take
    handler = sys.modules[addon.__name__ + ".cli"].main
    args = ["convert", str(video), "--landmarks", str(landmarks), "--end", "6", "--quiet"]
    assert handler(args + ["--csv", str(tmp_path / "b.csv"), "--out", str(tmp_path / "b.blend")]) == 0
    assert main(args + ["--csv", str(tmp_path / "s.csv"), "--out", str(tmp_path / "s.blend")]) == 0
    capfd.readouterr()
    assert (tmp_path / "b.csv").read_text() == (tmp_path / "s.csv").read_text()

    def summary(path):
        bpy.ops.wm.open_mainfile(filepath=str(path))
        face = next(o for o in bpy.data.objects if o.type == "MESH" and o.data.shape_keys)
        keys = [k.name for k in face.data.shape_keys.key_blocks]
        return (sorted(o.name for o in bpy.data.objects), sorted(a.name for a in bpy.data.actions),
                sorted(c.name for c in bpy.data.movieclips), keys, bpy.context.scene.frame_start,
                bpy.context.scene.frame_end)

    assert summary(tmp_path / "b.blend") == summary(tmp_path / "s.blend")
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)


def test_tracking_loop_runs_opencv_on_one_thread_and_restores_it(smile_take, monkeypatch):
    from solver.landmarks import load_landmarks
    from solver.pipeline import run_conversion

    video, landmarks, _ = smile_take
    monkeypatch.delenv("FACSPLUS_THREADS", raising=False)
    before = cv2.getNumThreads()
    cv2.setNumThreads(2)
    seen = []
    try:
        run_conversion(video, load_landmarks(landmarks), end=3,
                       progress=lambda done, total, fps: seen.append(cv2.getNumThreads()))
        assert seen and set(seen) == {1}
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)
