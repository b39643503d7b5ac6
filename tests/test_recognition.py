"""Training, the expression database, recognition and the command functions (§6.2, §7.2)."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest

from solver import MODEL_VERSION
from solver import analysis as an
from solver import recognition as rc
from solver import synth_subjects as ss
from solver.actuators import N_ACTUATORS


@pytest.fixture(scope="module")
def subjects():
    return ss.make_subjects(5, seed=11)


def _measured(spec):
    t, a = ss.true_actuations(spec)
    return t, ss.measured_actuations(spec, a)


def _samples(subjects, takes=2):
    out = []
    for spec in ss.dataset(subjects, takes, seed=3):
        t, m = _measured(spec)
        out.append((m, spec.label, spec.subject.name, t))
    return out


def _write_result(path, actuations, timestamps, frames=None, displacements=None, meta=None):
    """A result archive with the keys the lead's writer uses (DESIGN.md "Result")."""
    T = actuations.shape[0]
    frames = np.arange(T) if frames is None else frames
    arrays = {"actuations": actuations, "frames": frames, "timestamps": timestamps,
              "confidence": np.ones(T), "success": np.ones(T, bool),
              "metadata_json": np.array(json.dumps(meta or {"model_hash": "abc",
                                                            "video": {"fps": 30.0}}))}
    if displacements is not None:
        arrays["displacements"] = displacements
    np.savez_compressed(path, **arrays)
    return str(path)


def test_leave_one_subject_out_recognises_every_class(subjects):
    samples = _samples(subjects)
    feats = [rc.clip_feature(a, t, an.FeatureOptions())[0] for a, _, _, t in samples]
    truth, pred, held = rc.leave_one_subject_out(np.array(feats), [s[1] for s in samples],
                                                 [s[2] for s in samples])
    assert len(truth) == len(samples) == 5 * 5 * 2
    assert set(held) == {s.name for s in subjects}
    assert np.mean(np.array(truth) == np.array(pred)) >= 0.96


def test_train_and_recognise_a_held_out_subject(subjects, tmp_path):
    db = rc.train(_samples(subjects[:4]), source="test")
    assert db["model_version"] == MODEL_VERSION
    assert db["classes"] == list(ss.CLASSES)
    assert db["counts"] == {c: 8 for c in ss.CLASSES}
    for c in ss.CLASSES:
        assert np.linalg.norm(db["means"][c]) == pytest.approx(1.0, abs=1e-5)
    rc.save_db(db, tmp_path / "db.json")
    loaded = rc.load_db(tmp_path / "db.json")
    for spec in ss.dataset(subjects[4:], 1, seed=9):
        t, m = _measured(spec)
        recs = rc.recognise(rc.ResultSeries(m, np.arange(len(t)), t, {}), loaded)
        assert len(recs) >= 1
        top = max(recs, key=lambda r: r.event.peak_norm)
        assert top.label == spec.label
        assert [c for c, _ in top.ranking] and len(top.ranking) == 5
        scores = [s for _, s in top.ranking]
        assert scores == sorted(scores, reverse=True)


def test_temporal_profile_option_is_stored_and_used(subjects):
    db = rc.train(_samples(subjects[:2], takes=1), options=an.FeatureOptions(temporal=True))
    assert db["feature"]["temporal"] is True
    assert len(db["means"]["smile"]) == N_ACTUATORS + 210
    spec = ss.make_clip(subjects[3], "smile", seed=5)
    t, m = _measured(spec)
    assert rc.recognise(rc.ResultSeries(m, np.arange(len(t)), t, {}), db)[0].label == "smile"


def test_database_from_another_model_version_is_refused(subjects, tmp_path):
    db = rc.train(_samples(subjects[:1], takes=1))
    db["model_version"] = "0-old"
    rc.save_db(db, tmp_path / "old.json")
    with pytest.raises(rc.DatabaseError, match="model version '0-old'"):
        rc.load_db(tmp_path / "old.json")
    (tmp_path / "junk.json").write_text('{"hello": 1}')
    with pytest.raises(rc.DatabaseError, match="not a FACS\\+ expression database"):
        rc.load_db(tmp_path / "junk.json")
    with pytest.raises(rc.DatabaseError, match="no such file"):
        rc.load_db(tmp_path / "missing.json")
    # the command: one line on stderr, exit 2
    t, m = _measured(ss.make_clip(subjects[0], "smile"))
    res = _write_result(tmp_path / "r.npz", m, t)
    out, err = io.StringIO(), io.StringIO()
    assert rc.recognize_command(res, db=tmp_path / "old.json", stdout=out, stderr=err) == 2
    assert out.getvalue() == "" and err.getvalue().count("\n") == 1
    assert "model version" in err.getvalue()


def test_empty_or_unlabelled_training_is_refused(tmp_path):
    with pytest.raises(rc.TrainingError, match="empty"):
        rc.train([])
    with pytest.raises(rc.TrainingError, match="no label"):
        rc.train([(np.zeros((20, 36)), "", "s1")])
    with pytest.raises(rc.TrainingError, match="unknown label 'happy'"):
        rc.train([(np.zeros((20, 36)), "happy", "s1")])
    with pytest.raises(rc.TrainingError, match="no expression event found"):
        rc.train([(np.zeros((20, 36)), "smile", "s1")])
    cases = {"": "empty", "video,landmarks,label,subject\n": "no clips",
             "video,label\nx.npz,smile\n": "lacks the column(s) landmarks, subject",
             "video,landmarks,label,subject\nx.npz,,,s1\n": "x.npz has no label"}
    for i, (text, msg) in enumerate(cases.items()):
        lst = tmp_path / f"list{i}.csv"
        lst.write_text(text)
        out, err = io.StringIO(), io.StringIO()
        assert rc.train_command(lst, tmp_path / "db.json", stdout=out, stderr=err) == 2, text
        assert msg in err.getvalue() and err.getvalue().count("\n") == 1
        assert not (tmp_path / "db.json").exists()
    err = io.StringIO()
    assert rc.train_command(tmp_path / "nope.csv", tmp_path / "db.json", stderr=err) == 3
    assert "cannot read training list" in err.getvalue()


def test_train_command_from_results_and_videos(subjects, tmp_path):
    rows = ["video,landmarks,label,subject"]
    for k, spec in enumerate(ss.dataset(subjects[:2], 1, seed=1)):
        t, m = _measured(spec)
        _write_result(tmp_path / f"c{k}.npz", m, t)
        rows.append(f"c{k}.npz,,{spec.label},{spec.subject.name}")
    # one "video": converted by the callable the CLI passes (the pipeline)
    spec = ss.make_clip(subjects[2], "anger")
    t, m = _measured(spec)
    (tmp_path / "clip.mp4").write_bytes(b"not decoded here")
    rows.append("clip.mp4,clip.landmarks.json,anger,s3")
    (tmp_path / "list.csv").write_text("\n".join(rows) + "\n")
    calls = []

    def convert(video, landmarks, quality):
        calls.append((video, landmarks, quality))
        return rc.ResultSeries(m, np.arange(len(t)), t, {"model_hash": "abc", "quality": quality})

    out, err = io.StringIO(), io.StringIO()
    code = rc.train_command(tmp_path / "list.csv", tmp_path / "db.json", convert=convert,
                            stdout=out, stderr=err)
    assert code == 0, err.getvalue()
    # videos are converted with the analysis preset (not convert's faster default) ...
    assert calls == [(str(tmp_path / "clip.mp4"), str(tmp_path / "clip.landmarks.json"), "accurate")]
    db = rc.load_db(tmp_path / "db.json")
    assert db["counts"]["anger"] == 3 and db["model_hash"] == "abc"
    # ... and the results of unknown preset (the .npz rows) leave the database's preset open
    assert db["quality"] is None
    assert "trained 11 clips of 3 subjects" in out.getvalue()
    # without the pipeline a video cannot be used
    err = io.StringIO()
    assert rc.train_command(tmp_path / "list.csv", tmp_path / "db2.json", stderr=err) == 2
    assert "needs the conversion pipeline" in err.getvalue()
    # a clip with no expression: exit 1, named
    _write_result(tmp_path / "flat.npz", np.zeros((40, 36)), np.arange(40) / 30)
    (tmp_path / "flat.csv").write_text("video,landmarks,label,subject\nflat.npz,,smile,s1\n")
    err = io.StringIO()
    assert rc.train_command(tmp_path / "flat.csv", tmp_path / "db3.json", stderr=err) == 1
    assert err.getvalue().startswith(f"facsplus train: {tmp_path / 'flat.npz'} (line 2, smile): "
                                     "no expression event found")


def test_recognize_command_json_and_text(subjects, tmp_path):
    db = rc.train(_samples(subjects[:3], takes=1))
    rc.save_db(db, tmp_path / "db.json")
    spec = ss.make_clip(subjects[4], "surprise")
    t, m = _measured(spec)
    frames = np.arange(len(t)) + 7              # the result starts at video frame 7
    res = _write_result(tmp_path / "r.npz", m, t, frames=frames)
    out, err = io.StringIO(), io.StringIO()
    assert rc.recognize_command(res, db=tmp_path / "db.json", as_json=True,
                                stdout=out, stderr=err) == 0
    doc = json.loads(out.getvalue())
    assert list(doc) == ["events"] and len(doc["events"]) >= 1
    ev = doc["events"][0]
    assert list(ev) == ["start", "end", "ranking"]
    assert ev["ranking"][0]["class"] == "surprise"
    assert [r["class"] for r in ev["ranking"]] and len(ev["ranking"]) == 5
    onset = spec.onset_s * spec.fps + 7
    assert abs(ev["start"] - onset) <= 4 and ev["end"] > ev["start"]
    out = io.StringIO()
    assert rc.recognize_command(res, db=tmp_path / "db.json", stdout=out, stderr=err) == 0
    assert out.getvalue().startswith(f"event 1: frames {ev['start']}-{ev['end']}: surprise\n")
    # a neutral clip: exit 0, empty list, the message on stderr
    flat = _write_result(tmp_path / "flat.npz",
                         np.random.default_rng(0).normal(0, 0.01, (50, 36)), np.arange(50) / 30)
    out, err = io.StringIO(), io.StringIO()
    assert rc.recognize_command(flat, db=tmp_path / "db.json", as_json=True,
                                stdout=out, stderr=err) == 0
    assert json.loads(out.getvalue()) == {"events": []}
    assert "no expression event found" in err.getvalue()
    out = io.StringIO()
    assert rc.recognize_command(flat, db=tmp_path / "db.json", stdout=out, stderr=err) == 0
    assert out.getvalue() == "no expression event found\n"
    # unreadable inputs
    err = io.StringIO()
    assert rc.recognize_command(tmp_path / "none.npz", db=tmp_path / "db.json", stderr=err) == 3
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    assert rc.recognize_command(tmp_path / "bad.npz", db=tmp_path / "db.json", stderr=err) == 3
    assert all("\n" not in line for line in err.getvalue().splitlines())


def test_shipped_default_database_is_valid_and_recognises(subjects):
    if not rc.DEFAULT_DB.exists():
        pytest.skip("data/default_db.json not built yet")
    db = rc.load_db()
    assert set(db["classes"]) == set(ss.CLASSES) and len(db["subjects"]) >= 8
    spec = ss.make_clip(ss.make_subjects(12, seed=77)[11], "disgust", seed=123)
    t, m = _measured(spec)
    assert rc.recognise(rc.ResultSeries(m, np.arange(len(t)), t, {}), db)[0].label == "disgust"


def test_basis_command_writes_pca_with_variance(tmp_path):
    rng = np.random.default_rng(2)
    dirs, _ = np.linalg.qr(rng.standard_normal((90, 2)))
    paths = []
    for k in range(2):
        X = rng.standard_normal((30, 2)) @ dirs.T
        paths.append(_write_result(tmp_path / f"b{k}.npz", np.zeros((30, 36)), np.arange(30) / 30,
                                   displacements=X.reshape(30, 30, 3)))
    out, err = io.StringIO(), io.StringIO()
    assert rc.basis_command(paths, tmp_path / "basis.npz", modes=dirs, stdout=out, stderr=err) == 0
    with np.load(tmp_path / "basis.npz") as z:
        assert z["components"].shape[0] == 90
        assert z["explained"][:2].sum() == pytest.approx(1.0, abs=1e-6)
        assert z["principal_angles_deg"].max() < 1e-3
    assert "PC1" in out.getvalue()
    nodisp = _write_result(tmp_path / "nd.npz", np.zeros((5, 36)), np.arange(5) / 30)
    err = io.StringIO()
    assert rc.basis_command([nodisp], tmp_path / "b2.npz", stderr=err) == 3
    assert "no 'displacements'" in err.getvalue()


def test_timeline_markers_name_class_event_and_phase(subjects):
    db = rc.train(_samples(subjects[:2], takes=1))
    spec = ss.make_clip(subjects[3], "anger")
    t, m = _measured(spec)
    frames = np.arange(len(t)) + 3
    recs = rc.recognise(rc.ResultSeries(m, frames, t, {}), db)
    marks = rc.timeline_markers(recs, frames)
    names = [n for n, _ in marks]
    assert names[:4] == ["anger#1:application", "anger#1:release", "anger#1:relaxation",
                         "anger#1:end"]
    fr = [f for _, f in marks[:4]]
    assert fr == sorted(fr) and fr[0] == recs[0].start_frame and fr[2] == recs[0].end_frame


def test_conversion_errors_keep_the_convert_exit_codes(tmp_path):
    from solver.video import VideoError

    class NoFaceError(RuntimeError):
        pass

    (tmp_path / "v.mp4").write_bytes(b"x")
    for exc, code in ((VideoError("v.mp4: not a video"), 3), (NoFaceError("no face found"), 4),
                      (RuntimeError("tracker exploded"), 1)):
        def convert(video, landmarks, quality, exc=exc):
            raise exc
        err = io.StringIO()
        assert rc.recognize_command(tmp_path / "v.mp4", convert=convert, stdout=io.StringIO(),
                                    stderr=err) == code
        assert err.getvalue().count("\n") == 1 and str(exc) in err.getvalue()


def test_recognize_converts_videos_with_the_database_preset(subjects, tmp_path, monkeypatch):
    """A database records the preset its clips were converted with; ``recognize`` converts a
    video with that one, whatever ``convert``'s default or ``$FACSPLUS_QUALITY`` is, and notes a
    result of another preset."""
    monkeypatch.setenv("FACSPLUS_QUALITY", "fast")
    spec = ss.make_clip(subjects[4], "surprise")
    t, m = _measured(spec)
    (tmp_path / "v.mp4").write_bytes(b"converted by the callable")
    calls = []

    def convert(video, landmarks, quality):
        calls.append(quality)
        return rc.ResultSeries(m, np.arange(len(t)), t, {"quality": quality})

    for quality in ("accurate", "fast", None):
        db = rc.train(_samples(subjects[:3], takes=1), quality=quality)
        rc.save_db(db, tmp_path / "db.json")
        out, err = io.StringIO(), io.StringIO()
        assert rc.recognize_command(tmp_path / "v.mp4", db=tmp_path / "db.json", convert=convert,
                                    stdout=out, stderr=err) == 0, err.getvalue()
        assert out.getvalue().startswith("event 1:") and ": surprise\n" in out.getvalue()
        assert err.getvalue() == ""
    # a database without a recorded preset (built before presets existed) means accurate
    assert calls == ["accurate", "fast", "accurate"]
    # an unknown $FACSPLUS_QUALITY is a usage error for train, as for convert (one line, exit 2)
    monkeypatch.setenv("FACSPLUS_QUALITY", "bogus")
    (tmp_path / "list.csv").write_text("video,landmarks,label,subject\nv.mp4,,smile,s1\n")
    err = io.StringIO()
    assert rc.train_command(tmp_path / "list.csv", tmp_path / "db2.json", convert=convert,
                            stderr=err) == 2
    assert "unknown quality 'bogus'" in err.getvalue() and err.getvalue().count("\n") == 1
    assert not (tmp_path / "db2.json").exists()
    monkeypatch.setenv("FACSPLUS_QUALITY", "fast")
    assert rc.load_db()["quality"] == "accurate"          # the shipped database
    # a result .npz converted with another preset than the database's: a one-line note
    res = _write_result(tmp_path / "r.npz", m, t, meta={"parameters": {"quality": "fast"}})
    db = rc.train(_samples(subjects[:3], takes=1), quality="accurate")
    rc.save_db(db, tmp_path / "db.json")
    out, err = io.StringIO(), io.StringIO()
    assert rc.recognize_command(res, db=tmp_path / "db.json", stdout=out, stderr=err) == 0
    assert err.getvalue().count("\n") == 1 and "'accurate' analysis, this result with 'fast'" in err.getvalue()


def test_a_database_of_another_format_or_with_unusable_means_is_refused(subjects, tmp_path):
    db = rc.train(_samples(subjects[:1], takes=1))
    for name, edit, message in (
            ("v2", lambda d: d.__setitem__("format_version", 2), "format version 2"),
            ("nan", lambda d: d["means"].__setitem__(d["classes"][0], [None] * len(
                d["means"][d["classes"][0]])), "not all numbers"),
            ("turbo", lambda d: d.__setitem__("quality", "turbo"), "unknown analysis preset 'turbo'")):
        bad = json.loads(json.dumps(db))
        edit(bad)
        (tmp_path / f"{name}.json").write_text(json.dumps(bad))
        with pytest.raises(rc.DatabaseError, match=message):
            rc.load_db(tmp_path / f"{name}.json")
    t, m = _measured(ss.make_clip(subjects[0], "smile"))
    res = _write_result(tmp_path / "r.npz", m, t)
    out, err = io.StringIO(), io.StringIO()
    assert rc.recognize_command(res, db=tmp_path / "nan.json", as_json=True, stdout=out,
                                stderr=err) == 2
    assert out.getvalue() == "" and err.getvalue().count("\n") == 1


def test_a_result_whose_arrays_do_not_fit_is_not_a_result(tmp_path):
    T = 12
    cases = {
        "short_disp": dict(actuations=np.zeros((T, 36)), displacements=np.zeros((T - 2, 10, 3))),
        "flat_disp": dict(actuations=np.zeros((T, 36)), displacements=np.zeros((T, 30))),
        "no_frames": dict(actuations=np.zeros((0, 36))),
        "nan": dict(actuations=np.full((T, 36), np.nan)),
    }
    for name, arrays in cases.items():
        n = arrays["actuations"].shape[0]
        _write_result(tmp_path / f"{name}.npz", arrays["actuations"], np.arange(n) / 30,
                      displacements=arrays.get("displacements"))
        with pytest.raises(rc.ResultError):
            rc.load_result(tmp_path / f"{name}.npz")
        err = io.StringIO()
        assert rc.basis_command([tmp_path / f"{name}.npz"], tmp_path / "b.npz", stderr=err) == 3
        assert err.getvalue().count("\n") == 1 and "Traceback" not in err.getvalue()
    assert not (tmp_path / "b.npz").exists()


def test_outputs_are_checked_before_any_clip_is_converted(subjects, tmp_path):
    t, m = _measured(ss.make_clip(subjects[0], "smile"))
    _write_result(tmp_path / "clip.npz", m, t)
    (tmp_path / "list.csv").write_text("video,landmarks,label,subject\nclip.mp4,,smile,s1\n")
    calls = []

    def convert(*args):
        calls.append(args)
        raise AssertionError("converted before the output was checked")

    (tmp_path / "a_folder").mkdir()
    for out, message in ((tmp_path / "a_folder", "it is a folder"),
                         (tmp_path / "missing" / "db.json", "does not exist")):
        err = io.StringIO()
        assert rc.train_command(tmp_path / "list.csv", out, convert=convert, stderr=err) == 5
        assert message in err.getvalue() and err.getvalue().count("\n") == 1
        err = io.StringIO()
        assert rc.basis_command([tmp_path / "clip.npz"], out, stderr=err) == 5
        assert message in err.getvalue()
    assert calls == [] and not (tmp_path / "missing").exists()


def test_training_lists_from_a_spreadsheet(subjects, tmp_path):
    """Excel's "CSV UTF-8" starts with a BOM; hand-typed headers have spaces; Latin-1 is refused
    with one line naming the list."""
    t, m = _measured(ss.make_clip(subjects[0], "smile"))
    _write_result(tmp_path / "clip.npz", m, t)
    (tmp_path / "bom.csv").write_bytes("video, landmarks, label, subject\nclip.npz,,smile,s1\n"
                                       .encode("utf-8-sig"))
    rows = rc.read_training_list(tmp_path / "bom.csv")
    assert [(r["label"], r["subject"]) for r in rows] == [("smile", "s1")]
    (tmp_path / "latin.csv").write_bytes("video,landmarks,label,subject\nclip.npz,,smile,Jürgen\n"
                                         .encode("latin-1"))
    err = io.StringIO()
    assert rc.train_command(tmp_path / "latin.csv", tmp_path / "db.json", stderr=err) == 3
    assert f"cannot read training list {tmp_path / 'latin.csv'}: not UTF-8" in err.getvalue()


def test_landmarks_given_with_a_result_are_said_to_be_unused(subjects, tmp_path):
    t, m = _measured(ss.make_clip(subjects[0], "smile"))
    res = _write_result(tmp_path / "r.npz", m, t)
    out, err = io.StringIO(), io.StringIO()
    assert rc.recognize_command(res, landmarks=tmp_path / "x.json", as_json=True, stdout=out,
                                stderr=err) == 0
    assert "--landmarks is not used" in err.getvalue() and json.loads(out.getvalue())["events"]
