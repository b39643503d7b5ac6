"""CSV / JSON / result archive exactly per DESIGN.md "Output files"."""
from __future__ import annotations

import json
import os
import stat
from types import SimpleNamespace

import numpy as np
import pytest

from solver.actuators import ACTUATOR_IDS, AU_NAMES, LANDMARK_NAMES, au_intensities
from solver.outputs import OutputSet, csv_header, read_csv, write_csv, write_json, write_result


def fake_result(T=5, n=7, k=4, seed=0):
    rng = np.random.default_rng(seed)
    return SimpleNamespace(
        frames=np.arange(10, 10 + T), timestamps=np.arange(T) / 30.0,
        actuations=rng.uniform(-0.5, 1.5, (T, 36)), modal=rng.normal(size=(T, k)),
        displacements=rng.normal(size=(T, n, 3)).astype(np.float32),
        landmarks_px=rng.uniform(0, 300, (T, 14, 2)),
        pose=np.column_stack([rng.normal(size=T), rng.normal(size=T), 1 + 0.01 * rng.normal(size=T),
                              rng.normal(size=T)]),
        innovation=rng.uniform(size=T), confidence=rng.uniform(size=T),
        success=np.array([1, 1, 0, 1, 1], bool)[:T], placement=None)


def test_csv_header_order():
    h = csv_header()
    assert h[:8] == ["frame", "timestamp", "success", "confidence", "pose_tx", "pose_ty",
                     "pose_scale", "pose_roll"]
    assert h[8:10] == [f"lm_{LANDMARK_NAMES[0]}_x", f"lm_{LANDMARK_NAMES[0]}_y"]
    acts = h[8 + 28: 8 + 28 + 36]
    assert acts == [f"act_{a}" for a in ACTUATOR_IDS]
    assert h[8 + 28 + 36:] == [f"au_{a}" for a in AU_NAMES]


def test_csv_values_and_format(tmp_path):
    r = fake_result()
    path = tmp_path / "a.csv"
    write_csv(path, r)
    raw = path.read_bytes()
    assert b"\r" not in raw and b";" not in raw and raw.endswith(b"\n")
    cols = read_csv(path)
    np.testing.assert_array_equal(cols["frame"], r.frames)
    np.testing.assert_array_equal(cols["success"], r.success.astype(float))
    np.testing.assert_allclose(cols["act_zygomatic_major_l"], r.actuations[:, ACTUATOR_IDS.index("zygomatic_major_l")], atol=1e-5)
    np.testing.assert_allclose(cols["lm_chin_y"], r.landmarks_px[:, LANDMARK_NAMES.index("chin"), 1], atol=1e-3)
    np.testing.assert_allclose(cols["au_AU12"], au_intensities(r.actuations)[:, AU_NAMES.index("AU12")], atol=1e-3)
    assert all(np.isfinite(v).all() for v in cols.values())


def test_result_archive_roundtrip(tmp_path):
    r = fake_result()
    meta = {"facsplus_version": "0.1.0", "frames_failed": 1}
    path = tmp_path / "r.npz"
    write_result(path, r, meta)
    with np.load(path) as z:
        np.testing.assert_array_equal(z["actuations"], r.actuations)
        assert z["displacements"].shape == (5, 7, 3)
        assert json.loads(str(z["metadata_json"])) == meta


def test_output_set_is_all_or_nothing(tmp_path):
    targets = {"csv": tmp_path / "a.csv", "json": tmp_path / "a.json"}
    with pytest.raises(RuntimeError):
        with OutputSet(targets) as out:
            write_csv(out.temp("csv"), fake_result())
            raise RuntimeError("second output failed")
    assert list(tmp_path.iterdir()) == []
    with OutputSet(targets) as out:
        write_csv(out.temp("csv"), fake_result())
        write_json(out.temp("json"), {"a": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv", "a.json"]


def test_keyboard_interrupt_leaves_nothing(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with OutputSet({"csv": tmp_path / "a.csv"}) as out:
            out.check_writable()
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.name != "posix", reason="POSIX permission bits")
@pytest.mark.parametrize("umask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_outputs_get_the_permissions_open_would_give(tmp_path, umask):
    """The atomic writers rename a mkstemp file (private, 0o600) onto the output: the output must
    still get 0o666 less the umask, as a file opened for writing would."""
    from solver.cache import atomic_save_npz
    from solver.landmarks import parse_landmarks, save_landmarks
    from solver.recognition import save_db
    from solver.report import write_png

    old = os.umask(umask)
    try:
        with OutputSet({"csv": tmp_path / "a.csv", "json": tmp_path / "a.json"}) as out:
            write_csv(out.temp("csv"), fake_result())
            write_json(out.temp("json"), {"a": 1})
        pts = {name: [100.0 + 20 * i, 100.0 + 10 * (i % 5)] for i, name in enumerate(LANDMARK_NAMES)}
        save_landmarks(tmp_path / "a.landmarks.json",
                       parse_landmarks({"frame": 0, "image_size": [640, 360], "points": pts}))
        atomic_save_npz(tmp_path / "entry.npz", x=np.zeros(3))
        save_db({"means": {"smile": [0.0, 1.0]}}, tmp_path / "db.json")
        write_png(tmp_path / "figure.png", np.zeros((4, 4, 3), np.uint8))
    finally:
        os.umask(old)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == dict.fromkeys(["a.csv", "a.json", "a.landmarks.json", "entry.npz", "db.json",
                                   "figure.png"], 0o666 & ~umask)


def test_atomic_open_leaves_the_target_whole_on_an_interrupt(tmp_path):
    """``solver.cache.atomic_open``, behind the landmarks, the database, the PNGs, the cache and
    BENCHMARKS.md: an exception inside the block leaves the old file as it was and no temporary."""
    from solver.cache import atomic_open
    target = tmp_path / "db.json"
    target.write_text("old\n")
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(target, "w") as f:
            f.write("half of the new")
            raise KeyboardInterrupt
    assert target.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["db.json"]
    with atomic_open(target, "w") as f:
        f.write("new\n")
    assert target.read_text() == "new\n" and [p.name for p in tmp_path.iterdir()] == ["db.json"]


def test_a_killed_runs_temporaries_go_once_stale_and_the_json_is_renamed_last(tmp_path,
                                                                              monkeypatch):
    from solver import cache

    old = tmp_path / ".take.abcd1234.tmp.csv"        # what a SIGKILLed run leaves
    young = tmp_path / ".take.efgh5678.tmp.csv"      # a live run's, beside the same target
    other = tmp_path / ".notes.tmp.csv"
    for p in (old, young, other):
        p.write_text("partial")
    past = os.path.getmtime(old) - cache.STALE_TEMP_S - 60
    os.utime(old, (past, past))
    os.utime(other, (past, past))
    order = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (order.append(os.path.basename(b)),
                                                     real_replace(a, b)))
    targets = {"json": tmp_path / "take.json", "csv": tmp_path / "take.csv",
               "result": tmp_path / "take.npz"}
    with OutputSet(targets) as out:
        out.check_writable()
        for kind in targets:
            out.temp(kind).write_text(kind)
    assert order[-1] == "take.json" and sorted(order) == ["take.csv", "take.json", "take.npz"]
    assert not old.exists() and young.exists() and other.exists()
