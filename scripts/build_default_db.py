"""Rebuild ``data/default_db.json`` reproducibly from the project's synthetic subjects (issue 7).

    .venv/bin/python scripts/build_default_db.py [--source auto|pipeline|physics|crosstalk]
                                                 [--subjects 10] [--takes 4] [--peak-only]
                                                 [--reuse] [--figures DIR | --figures-only]

The shipped database is ``--source pipeline`` (what ``auto`` picks when the pipeline works):
200 conversions, about 50 minutes on a shared 2-core machine (the last rebuild); ``--reuse`` takes stored conversions of identical
clips.

Sources of the training actuations, best first (``auto`` takes the first one that works):

* ``pipeline`` — each clip is rendered (procedural skin on the subject's own face shape, warped by
  its muscles' static responses) and converted by the real pipeline
  (``solver.pipeline.run_conversion``);
* ``physics`` — the true actuation curves through the subject's own face physics (static responses
  of its FaceShape, perturbed) and image-plane noise, inverted with the generic face's responses
  (``synth_subjects.measured_actuations``);
* ``crosstalk`` — the true curves through a muscle cross-talk + noise model (no physics needed).

The database's ``source`` field records which one was used and with what parameters.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solver import synth_subjects as ss  # noqa: E402
from solver import recognition as rc  # noqa: E402
from solver.analysis import FeatureOptions, detect_events  # noqa: E402

SEED = 1995
#: takes per (subject, class) for each source: the pipeline is ~100× slower per clip
TAKES = {"pipeline": 4, "physics": 4, "crosstalk": 4}


def subject_physics(subjects):
    """(generic physics, {subject name: its own face physics}) — raises ImportError if absent."""
    from solver.facemodel import FaceShape, generic_face
    from solver.physics import face_physics

    generic = face_physics(generic_face())
    own = {s.name: face_physics(generic_face(FaceShape(**s.shape))) for s in subjects}
    return generic, own


#: Rendered-clip size: small enough that 200 conversions take under an hour on 2 cores (the first
#: builds also stayed below a since-fixed 32767-column remap limit of the tracker).
RENDER_SIZE = (240, 240)


def clip_cache_dir() -> Path:
    """Where converted synthetic clips are kept (so the benchmark can reuse the DB's conversions)."""
    from solver.cache import cache_dir
    d = cache_dir() / "synth_clips"
    d.mkdir(parents=True, exist_ok=True)
    return d


def pipeline_actuations(spec, workdir: Path, *, use_cache: bool = False):
    """Render ``spec`` and run the real conversion on it; returns (timestamps, actuations).

    Every conversion is stored under :func:`clip_cache_dir`, keyed by the clip's parameters (not
    by the solver's code): the database build always converts afresh (``use_cache=False``) and
    the benchmark's ``--source pipeline`` reuses exactly those conversions.
    """
    import hashlib
    import numpy as np
    from solver.cache import atomic_save_npz
    from solver.landmarks import parse_landmarks
    from solver.pipeline import ANALYSIS_QUALITY, run_conversion

    h = hashlib.sha256(repr((spec.subject.name, spec.subject.shape, spec.label, spec.take,
                             spec.seed, spec.fps, RENDER_SIZE)).encode())
    key = clip_cache_dir() / f"{spec.subject.name}_{spec.label}_{spec.take}_{h.hexdigest()[:16]}.npz"
    if use_cache and key.exists():
        with np.load(key) as z:
            return z["timestamps"], z["actuations"]
    video = workdir / f"{spec.subject.name}_{spec.label}_{spec.take}.mp4"
    clip = ss.render_clip(spec, video, image_size=RENDER_SIZE)
    res = run_conversion(str(video), parse_landmarks(clip.landmarks), quality=ANALYSIS_QUALITY)
    atomic_save_npz(key, timestamps=res.timestamps, actuations=res.actuations, truth=clip.truth,
                    frames=res.frames)
    return res.timestamps, res.actuations


def collect(source: str, subjects, takes: int, log=print, reuse: bool = False):
    """[(actuations, label, subject, timestamps)] for every subject × class × take."""
    specs = ss.dataset(subjects, takes, seed=SEED)
    samples = []
    if source == "pipeline":
        # take-major order: stopped early, every subject has the same number of converted takes
        specs = sorted(specs, key=lambda sp: (sp.take, sp.subject.index))
        with tempfile.TemporaryDirectory(prefix="facsplus_db_") as tmp:
            for i, spec in enumerate(specs):
                t0 = time.perf_counter()
                try:
                    t, a = pipeline_actuations(spec, Path(tmp), use_cache=reuse)
                except Exception as exc:   # one failed conversion must not sink the build
                    log(f"  [{i + 1}/{len(specs)}] {spec.subject.name} {spec.label}: FAILED "
                        f"({type(exc).__name__}: {exc})")
                    continue
                if not detect_events(a, t, fit=False):
                    # a lost track (all-zero actuations) must not poison the class means
                    log(f"  [{i + 1}/{len(specs)}] {spec.subject.name} {spec.label}: no "
                        f"expression event in the conversion, skipped")
                    continue
                samples.append((a, spec.label, spec.subject.name, t))
                log(f"  [{i + 1}/{len(specs)}] {spec.subject.name} {spec.label}: "
                    f"{len(t)} frames in {time.perf_counter() - t0:.1f} s")
        return samples
    generic = own = None
    if source == "physics":
        generic, own = subject_physics(subjects)
    for spec in specs:
        t, truth = ss.true_actuations(spec)
        phys = own[spec.subject.name] if own else None
        a = ss.measured_actuations(spec, truth, phys, estimator_physics=generic)
        samples.append((a, spec.label, spec.subject.name, t))
    return samples


def pick_source(requested: str, subjects) -> str:
    if requested != "auto":
        return requested
    try:
        import solver.pipeline  # noqa: F401
        from solver.physics import face_physics  # noqa: F401
        spec = ss.make_clip(subjects[0], "smile", seed=SEED)
        with tempfile.TemporaryDirectory() as tmp:
            pipeline_actuations(spec, Path(tmp))
        return "pipeline"
    except Exception as exc:
        print(f"pipeline not usable ({type(exc).__name__}: {exc}); trying physics", file=sys.stderr)
    try:
        subject_physics(subjects[:1])
        return "physics"
    except Exception as exc:
        print(f"physics not usable ({type(exc).__name__}: {exc}); using crosstalk", file=sys.stderr)
    return "crosstalk"


def describe(source: str, n_subjects: int, takes: int) -> str:
    what = {
        "pipeline": "rendered clips (procedural skin on each subject's FaceShape, warped by its "
                    "static muscle responses) converted by the real pipeline (run_conversion)",
        "physics": "true actuation curves passed through each subject's own face physics (its "
                   "FaceShape's static responses, perturbed per muscle), 0.15 mm image-plane "
                   "noise, inverted with the generic face's responses, plus the tracker lag "
                   "— not rendered video",
        "crosstalk": "true actuation curves passed through a muscle cross-talk + noise model "
                     "(no physics, no rendered video)",
    }[source]
    return (f"synthetic subjects (scripts/build_default_db.py, seed {SEED}): {n_subjects} "
            f"identities × 5 classes × {takes} takes; {what}")


def write_figures(out_dir: Path, db_path: str, source: str) -> list[Path]:
    """Report figures (``docs/img/report_*.png``) of one synthetic smile and raise_brow clip.

    The clip's actuations come from the same source as the database; its "observed" deformation
    is what the estimator reports by contract, ``U a(t)`` with the generic face's ``U``.
    """
    import numpy as np
    from solver import report as rp
    from solver.facemodel import generic_face
    from solver.physics import face_physics

    model = generic_face()
    U = np.asarray(face_physics(model).U)
    subjects = ss.make_subjects(12, seed=SEED + 1)       # identities not in the database
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for label, subj in (("smile", subjects[10]), ("raise_brow", subjects[11])):
        spec = ss.make_clip(subj, label, seed=SEED)
        if source == "pipeline":
            with tempfile.TemporaryDirectory() as tmp:      # the render is not kept
                t, a = pipeline_actuations(spec, Path(tmp))
        else:
            t, truth = ss.true_actuations(spec)
            generic, own = subject_physics([subj]) if source == "physics" else (None, {})
            a = ss.measured_actuations(spec, truth, own.get(subj.name), estimator_physics=generic)
        disp = (a @ U.T).reshape(len(t), -1, 3)
        series = rc.ResultSeries(a, np.arange(len(t)), t, {"model_hash": model.hash()}, disp)
        with tempfile.TemporaryDirectory() as tmp:
            files = rp.report(series, tmp, U=U, vertices=model.vertices, db=db_path)
            for f in files:
                if f.name == "features.png":       # the database's classes: once is enough
                    if label != "smile":
                        continue
                    dest = out_dir / "report_features.png"
                elif f.name == "groups.png":
                    dest = out_dir / f"report_groups_{label}.png"
                else:                               # deformation_<class>_<k>.png
                    dest = out_dir / f"report_deformation_{label}.png"
                dest.write_bytes(f.read_bytes())
                written.append(dest)
    return written


def real_figures(out_dir: Path, db_path: str, scale: float = 1.0) -> list[Path]:
    """Report figures of the real development clip (``../shared/data/single_face.mp4``),
    optionally rescaled by ``scale`` (landmarks follow)."""
    import json
    import cv2
    import numpy as np
    from solver import report as rp
    from solver.landmarks import parse_landmarks
    from solver.pipeline import ANALYSIS_QUALITY, run_conversion

    shared = ROOT.parent / "shared" / "data"
    cap = cv2.VideoCapture(str(shared / "single_face.mp4"))
    fps = cap.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.resize(f, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
    H, W = frames[0].shape[:2]
    lm = json.loads((shared / "single_face.landmarks.json").read_text())
    lm["image_size"] = [W, H]
    # pixel centres: x' + 0.5 = s (x + 0.5)
    lm["points"] = {k: [(x + 0.5) * scale - 0.5, (y + 0.5) * scale - 0.5]
                    for k, (x, y) in lm["points"].items()}
    written = []
    with tempfile.TemporaryDirectory() as tmp:
        video = Path(tmp) / "single_face_small.mp4"
        w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
        for f in frames:
            w.write(f)
        w.release()
        res = run_conversion(str(video), parse_landmarks(lm), quality=ANALYSIS_QUALITY)
        recs = rc.recognise(res, rc.load_db(db_path))
        for r in recs:
            print(f"single_face.mp4: frames {r.start_frame}-{r.end_frame}: "
                  + ", ".join(f"{c} {v:.3f}" for c, v in r.ranking))
        files = rp.report(res, Path(tmp) / "rep", U=np.asarray(res.physics.U),
                          vertices=np.asarray(res.placement.vertices), db=db_path)
        for f in files:
            if f.name == "features.png":
                continue
            dest = out_dir / ("report_real_" + (f.stem.rsplit("_", 1)[0] if f.stem.startswith(
                "deformation") else f.stem) + ".png")
            dest.write_bytes(f.read_bytes())
            written.append(dest)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", default="auto", choices=["auto", "pipeline", "physics", "crosstalk"])
    ap.add_argument("--subjects", type=int, default=10)
    ap.add_argument("--takes", type=int, default=None)
    ap.add_argument("--peak-only", action="store_true",
                    help="the thesis's peak-actuation feature only (default: with the temporal "
                         "profile, which measured better: BENCHMARKS.md 'recognition_pipeline')")
    ap.add_argument("-o", "--out", default=str(rc.DEFAULT_DB))
    ap.add_argument("--figures", metavar="DIR", help="also write report figures of a synthetic "
                    "smile and raise_brow clip into DIR (docs/img)")
    ap.add_argument("--real", action="store_true",
                    help="with --figures-only: figures of ../shared/data/single_face.mp4")
    ap.add_argument("--reuse", action="store_true",
                    help="pipeline: reuse stored conversions of identical clips")
    ap.add_argument("--figures-only", action="store_true",
                    help="only write the figures (with the existing database)")
    args = ap.parse_args(argv)
    subjects = ss.make_subjects(args.subjects, seed=SEED)
    source = pick_source(args.source, subjects)
    if args.figures_only:
        out_dir = Path(args.figures or ROOT / "docs" / "img")
        files = (real_figures(out_dir, args.out) if args.real
                 else write_figures(out_dir, args.out, source))
        for f in files:
            print(f"wrote {f}")
        return 0
    takes = args.takes or TAKES[source]
    print(f"building {args.out} from source '{source}' ({args.subjects} subjects, {takes} takes)")
    t0 = time.perf_counter()
    samples = collect(source, subjects, takes, reuse=args.reuse)
    skipped = len(subjects) * 5 * takes - len(samples)
    from solver.pipeline import ANALYSIS_QUALITY

    db = rc.train(samples, options=FeatureOptions(temporal=not args.peak_only),
                  quality=ANALYSIS_QUALITY if source == "pipeline" else None,
                  source=describe(source, args.subjects, takes)
                  + (f"; {skipped} clip(s) without a detected event in the conversion were left out"
                     if skipped else ""))
    db["build"] = {"script": "scripts/build_default_db.py", "source": source, "seed": SEED,
                   "subjects": args.subjects, "takes": takes}
    rc.save_db(db, args.out)
    print(f"wrote {args.out}: {sum(db['counts'].values())} clips in {time.perf_counter() - t0:.1f} s")
    if args.figures:
        for f in write_figures(Path(args.figures), args.out, source):
            print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
