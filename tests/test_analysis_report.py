"""``facsplus report`` figures and the OpenCV plotting helper."""
from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest

from solver import recognition as rc
from solver import report as rp
from solver import synth_subjects as ss
from solver.analysis import Event, detect_events
from solver.actuators import N_ACTUATORS


def test_nice_ticks_are_round_and_cover_the_range():
    for lo, hi in [(0, 1), (-0.37, 2.9), (0, 4.87), (100, 1234)]:
        t = rp.nice_ticks(lo, hi, 8)
        step = np.diff(t)
        assert np.allclose(step, step[0])
        mant = step[0] / 10 ** np.floor(np.log10(step[0]))
        assert min(abs(mant - m) for m in (1, 2, 2.5, 5, 10)) < 1e-9
        assert t[0] >= lo - 1e-9 and t[-1] <= hi + 1e-9 and t[0] - lo < step[0] and hi - t[-1] < step[0]
        assert 3 <= len(t) <= 12


def test_plot_maps_data_to_pixels_and_draws():
    img = rp.canvas(400, 300)
    p = rp.Plot(img, (50, 20, 350, 250), (0, 10), (-1, 1), title="t", xlabel="x", ylabel="y")
    X, Y = p.px([0, 10], [-1, 1])
    assert np.allclose(X, [50, 350]) and np.allclose(Y, [250, 20])
    before = img.copy()
    p.line(np.linspace(0, 10, 50), np.sin(np.linspace(0, 10, 50)), rp.PALETTE[0], label="sin")
    p.legend()
    changed = np.any(img != before, axis=2)
    assert changed[20:250, 50:350].sum() > 300
    # the line's colour appears where sin(5) lands
    x5, y5 = p.px(5.0, np.sin(5.0))
    patch = img[int(y5) - 3:int(y5) + 4, int(x5) - 3:int(x5) + 4].reshape(-1, 3).astype(int)
    assert np.min(np.abs(patch - np.array(rp.PALETTE[0])).sum(axis=1)) < 60


def test_facs_ramp_is_linear_up_hold_down():
    ev = Event(start=10, end=40, peak=20, peak_norm=1, apply_end=20, hold_end=30, relax_end=50,
               threshold=0.1, direction=np.ones(N_ACTUATORS) / 6)
    r = rp.facs_ramp(ev, 60, 0.8)
    assert r[9] == 0 and r[10] == 0 and r[15] == pytest.approx(0.4) and r[20] == pytest.approx(0.8)
    assert np.all(r[20:31] == pytest.approx(0.8)) and r[35] == pytest.approx(0.4) and r[40] == 0
    assert np.all(r[41:] == 0)


def _result_with_displacements(tmp_path, label="smile"):
    """A synthetic result: measured actuations and displacements from a smooth made-up U."""
    n = 150
    rng = np.random.default_rng(0)
    xy = rng.uniform(-60, 60, (n, 2))
    V = np.column_stack([xy, np.zeros(n)])
    centres = rng.uniform(-60, 60, (N_ACTUATORS, 2))
    w = np.exp(-((xy[:, None, :] - centres[None]) ** 2).sum(-1) / (2 * 15.0 ** 2))   # (n, 36)
    U = np.zeros((3 * n, N_ACTUATORS))
    U[1::3] = 10 * w                                   # each muscle lifts its neighbourhood
    spec = ss.make_clip(ss.make_subjects(1)[0], label)
    t, truth = ss.true_actuations(spec)
    a = ss.measured_actuations(spec, truth)
    disp = (a @ U.T).reshape(len(t), n, 3)
    path = tmp_path / f"{label}.npz"
    np.savez_compressed(path, actuations=a, frames=np.arange(len(t)), timestamps=t,
                        displacements=disp.astype(np.float32), placement_vertices=V,
                        metadata_json=np.array(json.dumps({"model_hash": None})))
    return path, U, V


def test_report_command_writes_readable_figures(tmp_path):
    path, U, V = _result_with_displacements(tmp_path)
    out, err = io.StringIO(), io.StringIO()
    code = rp.report_command(path, tmp_path / "rep", U=U, stdout=out, stderr=err)
    assert code == 0, err.getvalue()
    names = sorted(p.split("/")[-1] for p in out.getvalue().split())
    assert names == ["deformation_smile_1.png", "features.png", "groups.png"]
    for name in names:
        img = cv2.imread(str(tmp_path / "rep" / name))
        assert img is not None and img.shape[0] > 500 and img.shape[1] > 1000
        # not blank: a good share of non-white pixels, several distinct colours
        nonwhite = np.any(img < 240, axis=2).mean()
        assert 0.02 < nonwhite < 0.9, name
        assert len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 50


def test_report_without_physics_skips_the_deformation_figure(tmp_path):
    path, U, V = _result_with_displacements(tmp_path, "raise_brow")
    out, err = io.StringIO(), io.StringIO()
    assert rp.report_command(path, tmp_path / "rep", stdout=out, stderr=err) == 0
    assert "deformation" not in out.getvalue()
    assert "no deformation figures" in err.getvalue()
    err = io.StringIO()
    assert rp.report_command(tmp_path / "missing.npz", tmp_path / "rep2", stderr=err) == 3
    assert err.getvalue().count("\n") == 1


def test_deformation_bands_are_means_per_face_height():
    V = np.array([[0, 50, 0], [0, 49, 0], [0, -50, 0], [0, -49.5, 0]], float)
    band, edges = rp._bands(V, 2)
    assert band.tolist() == [0, 0, 1, 1]
    mag = np.array([[1.0, 3.0, 10.0, 20.0]])
    np.testing.assert_allclose(rp._band_means(mag, band, 2), [[2.0], [15.0]])


def test_a_failed_report_leaves_no_folder_it_made(tmp_path):
    path, U, _ = _result_with_displacements(tmp_path)
    missing_db = tmp_path / "no_db.json"        # fails after the folder is made
    err = io.StringIO()
    assert rp.report_command(path, tmp_path / "new" / "rep", U=U, db=missing_db, stderr=err) == 3
    assert err.getvalue().count("\n") == 1 and not (tmp_path / "new" / "rep").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    assert rp.report_command(path, tmp_path / "mine", U=U, db=missing_db, stderr=io.StringIO()) == 3
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_a_report_into_an_earlier_reports_folder_leaves_none_of_its_figures(tmp_path):
    path, U, _ = _result_with_displacements(tmp_path)
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "deformation_anger_2.png").write_bytes(b"an earlier report's")
    (tmp_path / "rep" / "notes.txt").write_text("keep me")
    out = io.StringIO()
    assert rp.report_command(path, tmp_path / "rep", U=U, stdout=out, stderr=io.StringIO()) == 0
    assert sorted(p.name for p in (tmp_path / "rep").iterdir()) == [
        "deformation_smile_1.png", "features.png", "groups.png", "notes.txt"]
