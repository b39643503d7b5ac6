"""Round trip (issue 5): perturbed-model clips analysed by the generic face; table in BENCHMARKS.md.

Each case is generated twice: by a *perturbed* model (finer mesh, moved muscle insertions, other
stiffness; see ``solver/roundtrip.py``) and by the analysing model itself ("same model" row), both
with the same head motion, camera noise (σ = 2) and mp4v round trip.

    .venv/bin/python benchmarks/bench_roundtrip.py [--cases smile,anger] [--frames 40] [--no-write]
        [--sparsity Z]   (the feed-forward's sparsity prior z, 0 = off; default: EstimatorOptions')
        [--noise SIGMA] [--no-codec]   (the camera: grey-level noise, mp4v round trip)
        [--reference-flow]   (also each perturbed clip with the tracker's flow refined by OpenCV's
                              Dual TV-L1: is our flow what limits the goals?  About 25x slower)

Only the full default set-up (any ``--quality``) writes its tables to BENCHMARKS.md, and the same
with ``--no-codec`` or ``--noise 0`` (each a section of its own: what the codec and the noise cost);
any other set-up is printed only.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks._report import machine_line, write_section  # noqa: E402
from solver.estimation import EstimatorOptions  # noqa: E402
from solver.facemodel import generic_face  # noqa: E402
from solver.physics import face_physics  # noqa: E402
from solver.roundtrip import (ASTRONAUT_LANDMARKS, ASTRONAUT_SIZE, CASES, analyse, astronaut_frame,  # noqa: E402
                              make_clip, perturbed_face, place_face, scores)

FPS = 30.0


def reference_flow(prev, nxt, levels, *, roi=None, **options):
    """:func:`solver.flow.estimate_flow`, then OpenCV's Dual TV-L1 from it in the box (a diagnostic).

    TV-L1 is the most accurate flow of ``flowbench``'s face sets (face_small EPE 0.064 px against
    our 0.093) at ~160x the flow's time (about 25x the tracker's time per frame with ``accurate``'s
    refinement).  It has no covariance, so ours is kept: this asks what a better flow *value*
    gives the same estimator, not how a second method weighs its own errors.
    """
    import cv2
    from solver.flow import estimate_flow
    flow, cov = estimate_flow(prev, nxt, levels, roi=roi, **options)
    h, w = prev.shape
    x0, y0, x1, y1 = roi if roi is not None else (0, 0, w, h)
    margin = 16
    x0, y0, x1, y1 = max(0, x0 - margin), max(0, y0 - margin), min(w, x1 + margin), min(h, y1 + margin)
    to_u8 = lambda a: (np.clip(a[y0:y1, x0:x1], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)  # noqa: E731
    tvl1 = cv2.optflow.DualTVL1OpticalFlow_create()
    tvl1.setUseInitialFlow(True)
    refined = tvl1.calc(to_u8(prev), to_u8(nxt), np.ascontiguousarray(flow[y0:y1, x0:x1]))
    flow = flow.copy()
    flow[y0:y1, x0:x1] = refined
    return flow, cov


def _fmt_option(v) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_fmt_option(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (tuple, list)):
        return "(" + ", ".join(_fmt_option(x) for x in v) + ")"
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def _fmt_bounds(bounds) -> str:
    return "none" if bounds is None else f"[{bounds[0]:g}, {bounds[1]:g}]".replace("-", "−")


def _against(value: float, goal: float) -> str:
    """``value (goal)`` to two decimals, or three where two would show them equal."""
    digits = 3 if f"{value:.2f}" == f"{goal:.2f}" else 2
    return f"{value:.{digits}f} ({goal:.{digits}f})"


def _fmt_groups(d: dict) -> str:
    return " ".join(f"{g}:{v:.2f}" for g, v in sorted(d.items())) or "–"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--density", type=float, default=1.4)
    ap.add_argument("--insertion-shift", type=float, default=0.1)
    ap.add_argument("--stiffness", type=float, default=0.2)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--quality", default="accurate", help="a solver.pipeline.QUALITY_PRESETS name")
    ap.add_argument("--sparsity", type=float, default=None,
                    help="feed-forward sparsity prior z (EstimatorOptions.sparsity; 0 = off)")
    ap.add_argument("--noise", type=float, default=2.0, help="camera noise σ in grey levels")
    ap.add_argument("--no-codec", action="store_true", help="skip the mp4v encode/decode round trip")
    ap.add_argument("--seed", type=int, default=10,
                    help="noise and head-motion seed of the first case (the i-th case takes seed + i)")
    ap.add_argument("--reference-flow", action="store_true",
                    help="also analyse each perturbed clip with Dual TV-L1 refining the tracker's flow")
    args = ap.parse_args(argv)
    from solver.pipeline import quality_preset
    quality, preset = quality_preset(args.quality)
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"unknown case {unknown[0]!r}: use {', '.join(CASES)}")
    est_kw = dict(preset.pop("estimator", None) or {})       # the preset's estimator options ...
    if args.sparsity is not None:                             # ... with --sparsity on top
        est_kw["sparsity"] = args.sparsity
    est_opts = EstimatorOptions(**est_kw)
    t0 = time.perf_counter()
    model = generic_face()
    physics = face_physics(model)
    ref = astronaut_frame()
    placement = place_face(model, ASTRONAUT_LANDMARKS, ASTRONAUT_SIZE)
    gm, gph = perturbed_face(args.density, insertion_shift=args.insertion_shift, stiffness=args.stiffness)
    gpl = place_face(gm, ASTRONAUT_LANDMARKS, ASTRONAUT_SIZE)
    print(f"models ready in {time.perf_counter() - t0:.1f} s (generator: {len(gm.vertices)} vertices)")
    rows = []
    reference_rows = []
    reference_seconds = 0.0
    worst = None
    for case in cases:
        i = CASES.index(case)            # the case's own seed: a --cases subset repeats the full table's clips
        for kind in ("perturbed", "same model"):
            gen = (gm, gpl, gph) if kind == "perturbed" else (model, placement, physics)
            t1 = time.perf_counter()
            clip = make_clip(case, ref, *gen, FPS, frames=args.frames, seed=args.seed + i, noise=args.noise,
                             codec=not args.no_codec)
            t_analyse = time.perf_counter()
            tr, out = analyse(clip, model, physics, placement, FPS, estimator=est_opts, **preset)
            t_analyse = time.perf_counter() - t_analyse
            s = scores(clip, out, tr)
            dt = time.perf_counter() - t1
            ok_lm = s["lm_rms"] <= s["lm_goal"]
            ok_v = s["v_rms"] <= s["v_goal"]
            ok_pose = s["pose_t"] <= 0.3 and s["pose_r"] <= 0.3 and s["pose_s"] <= 0.3
            ok_r = all(v >= 0.9 for v in s["r"].values())
            ok_leak = all(v <= 0.15 for v in s["leak"].values())
            ok_lr = (s["lr_ratio"] <= 0.15) if case == "smile_left" else True
            s.update(case=case, kind=kind, ok=dict(lm=ok_lm, v=ok_v, pose=ok_pose, r=ok_r, leak=ok_leak, lr=ok_lr))
            rows.append(s)
            print(f"{case:12s} {kind:10s} lm {s['lm_rms']:.2f}/{s['lm_goal']:.2f}  v {s['v_rms']:.2f}/{s['v_goal']:.2f}"
                  f" (shown {s['v_shown_rms']:.2f})"
                  f"  pose {s['pose_t']:.2f}px {s['pose_r']:.2f}° {s['pose_s']:.2f}%  r {_fmt_groups(s['r'])}"
                  f"  leak {_fmt_groups(s['leak'])}  L/R {s['lr_ratio']:.2f}  failed {s['frames_failed']}  ({dt:.0f} s)")
            if kind == "perturbed" and args.reference_flow:
                t2 = time.perf_counter()
                tr_ref, out_ref = analyse(clip, model, physics, placement, FPS, estimator=est_opts,
                                          flow_function=reference_flow, **preset)
                ms_ref = 1000 * (time.perf_counter() - t2) / len(clip.frames)
                s_ref = scores(clip, out_ref, tr_ref)
                s_ref.update(case=case, ms_ref=ms_ref, ms_ours=1000 * t_analyse / len(clip.frames))
                reference_rows.append((s, s_ref))
                reference_seconds += time.perf_counter() - t2
                print(f"{case:12s} TV-L1      lm {s_ref['lm_rms']:.2f}  v {s_ref['v_rms']:.2f}  "
                      f"leak {_fmt_groups(s_ref['leak'])}  ({time.perf_counter() - t2:.0f} s)")
            if kind == "perturbed":
                score = s["lm_rms"] / s["lm_goal"]
                if worst is None or score > worst[0]:
                    worst = (score, case)
    y = lambda b: "✓" if b else "✗"  # noqa: E731
    # The camera ablations (no codec, no noise) are tables of their own: what each costs.
    camera = [(text, tag) for text, tag, off in (("without the mp4v round trip", "_no_codec", args.no_codec),
                                                 ("without camera noise", "_no_noise", args.noise == 0.0)) if off]
    lines = [
        "## Round trip: perturbed model → generic face (issue 5)" + ("" if quality == "accurate" else
                                                                   f" — quality `{quality}`")
        + "".join(f" — {text}" for text, _ in camera),
        "",
        f"{machine_line()}.  skimage astronaut ×1.5 about the face ({ASTRONAUT_SIZE[0]}×{ASTRONAUT_SIZE[1]}), "
        f"{args.frames} frames at {FPS:g} fps per case (neutral, raised-cosine onset, apex, offset).  "
        f"Generator: finer mesh (density {args.density}, {len(gm.vertices)} vs {len(model.vertices)} vertices), "
        f"linear muscles' insertions moved by up to {args.insertion_shift:.0%} of their length, skin moduli and "
        f"per-region thickness changed by up to ±{args.stiffness:.0%}, full dynamic response "
        "(`physics.simulate`), dense Clough–Tocher warp with `cv2.remap`, head motion (≤ 3 px, ≤ 4°, ±4%), "
        f"noise σ = {args.noise:g}, " + ("no codec" if args.no_codec else "mp4v encode/decode") + ".  "
        "*same model* = the analysing face generated the clip.  "
        f"Analysis preset `{quality}` ({', '.join(f'{k}={_fmt_option(v)}' for k, v in preset.items())}"
        + ("" if not est_opts.sparsity_groups else
           f", parts of one muscle share {est_opts.sparsity_group_share:g} of their sparsity prior: "
           + ", ".join("/".join(g) for g in est_opts.sparsity_groups)) + "; "
        "`solver.pipeline.QUALITY_PRESETS`).  "
        f"Feed-forward bounds {_fmt_bounds(est_opts.feedforward_bounds)} (`EstimatorOptions.feedforward_bounds`; "
        "below 0: a muscle relaxing below its resting tone) and sparsity prior "
        f"z = {est_opts.sparsity:g} (`EstimatorOptions.sparsity`, "
        f"{est_opts.sparsity_weighting} weighting; 0 = plain bounded least squares).",
        "",
        "Goals: landmark / interior-vertex 2-D RMS ≤ max(0.25 px, 10% of the motion RMS); pose ≤ 0.3 px, 0.3°, "
        "0.3%; active groups r ≥ 0.9; inactive groups' peak ≤ 15% of the top active group's peak; left-only "
        "smile: `_r` peak ≤ 15% of `_l`.",
        "",
        "*landmarks* are the shape keys' `U a` (what the .blend shows; with `calibrate_insertions` the "
        "shape keys are the generic face's responses with each linear muscle's insertion moved by the "
        "shift calibrated on the clip, `FaceTracker.insertion_shift`, and every frame's landmarks are "
        "those of the final calibration); *vertices* are the reported "
        "displacements: `U a` plus, at each measured vertex and fixed node, the posterior share of the "
        "measured motion it does not explain (`TrackerOptions.residual_motion`, `residual_on_fixed`).  "
        "Extra columns: *observed lm* = the landmarks of those displacements; *U a v* = the vertices of "
        "the shape keys alone; *shown v* = the vertices where the frame shows that skin, with the share "
        "of vertex-frames it does not in brackets: under a fold of the generating map (det(I + ∇D) < 0, "
        "skin pushed over skin) the frame shows other skin, and no flow measures the hidden skin's motion "
        "(`solver.roundtrip.shown_by_frame`; the goal counts every interior vertex); "
        "*Ψq̂ lm*, *Ψq̂ v* = landmark and vertex RMS of the Kalman estimate itself (modal "
        "basis) instead of the shape keys `U a`; *exact-fit leak* = the largest inactive group of the best "
        "bounded fit of the 36 shape keys to the true apex motion (no flow, no noise) — the identifiability "
        "limit of the muscle set (the shape keys as analysed: calibrated, if so); what limits *vertices*: "
        "*measured* = the flow's own last-pass vertex motion "
        "(mapped by 𝓜) at the same vertices; *span floor* = the best per-frame fit of the 36 shape keys to "
        "the true motion, with any actuations / with actuations in the feed-forward's bounds (no "
        "estimate `U a` can do better).",
        "",
        "| case | clip by | landmarks px (goal) | observed lm | Ψq̂ lm | vertices px (goal) | shown v (hidden) | "
        "U a v | Ψq̂ v | "
        "measured / span floor (any a / bounded a) | pose px / ° / % | r active groups | inactive peak / top | "
        "exact-fit leak | R/L | failed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in rows:
        o = s["ok"]
        lr = f"{s['lr_ratio']:.2f} {y(o['lr'])}" if s["case"] == "smile_left" else "–"
        lines.append(
            f"| {s['case']} | {s['kind']} | {_against(s['lm_rms'], s['lm_goal'])} {y(o['lm'])} | "
            f"{s['lm_observed_rms']:.2f} | {s['lm_modal_rms']:.2f} | "
            f"{_against(s['v_rms'], s['v_goal'])} {y(o['v'])} | {s['v_shown_rms']:.2f} ({s['v_hidden']:.1%}) | "
            f"{s['v_muscles_rms']:.2f} | {s['v_modal_rms']:.2f} | "
            f"{s['v_measured_rms']:.2f} / {s['v_span_rms']:.2f} / {s['v_span_bounded_rms']:.2f} | "
            f"{s['pose_t']:.2f} / {s['pose_r']:.2f} / {s['pose_s']:.2f} {y(o['pose'])} | "
            f"{_fmt_groups(s['r'])} {y(o['r'])} | {_fmt_groups(s['leak'])} {y(o['leak'])} | "
            f"{s['fit_leak']:.2f} | {lr} | {s['frames_failed']} |")
    if worst:
        lines += ["", f"Worst perturbed case by landmark error against its goal: **{worst[1]}**."]
    lines += ["", "Share of the squared vertex error on the quarter of the measured vertices the flow measured "
              "least (its own covariance, mean over the clip; a quarter would be an even spread): "
              + ", ".join(f"{s['case']} {s['v_low_info_share']:.2f}" for s in rows if s["kind"] == "perturbed")
              + " (perturbed); "
              + ", ".join(f"{s['case']} {s['v_low_info_share']:.2f}" for s in rows if s["kind"] != "perturbed")
              + " (same model)."]
    lines += ["", f"Total time {time.perf_counter() - t0 - reference_seconds:.0f} s"
              + (f" (and {reference_seconds:.0f} s for `--reference-flow`)." if reference_rows else ".")]
    md = "\n".join(lines)
    print(md)
    suffix = ("" if quality == "accurate" else f"_{quality}") + "".join(tag for _, tag in camera)
    # Only the full table of the set-up is the table of record (and, as sections of their
    # own, the same without the codec or without the noise).
    partial = [name for name, off in (("--cases", cases != list(CASES)), ("--frames", args.frames != 40),
                                      ("--sparsity", args.sparsity is not None),
                                      ("--noise", args.noise not in (2.0, 0.0)),
                                      ("--density", args.density != 1.4),
                                      ("--insertion-shift", args.insertion_shift != 0.1),
                                      ("--stiffness", args.stiffness != 0.2),
                                      ("--seed", args.seed != 10)) if off]
    if partial and not args.no_write:
        print(f"(not written to BENCHMARKS.md: {', '.join(partial)} differ from the issue's set-up)")
        args.no_write = True
    if not args.no_write:
        write_section("roundtrip" + suffix, md)
    if reference_rows:
        md_ref = _reference_table(reference_rows, quality)
        print(md_ref)
        if not args.no_write:
            write_section("roundtrip_reference_flow" + suffix, md_ref)
    return 0


def _reference_table(pairs, quality) -> str:
    """Ours against the TV-L1-refined flow on the perturbed clips (``--reference-flow``)."""
    y = lambda b: "✓" if b else "✗"  # noqa: E731
    lines = [
        f"### Is the flow the limit?  Perturbed clips with the flow refined by Dual TV-L1 (`{quality}`)",
        "",
        "`benchmarks/bench_roundtrip.py --reference-flow`: the same clips and estimator, each flow call "
        "followed by OpenCV's Dual TV-L1 started from our flow in the face box (our covariance kept; "
        "`reference_flow`).  Cells: ours → TV-L1; ✓/✗ for the TV-L1 row against the same goals.",
        "",
        "| case | landmarks px (goal) | vertices px (goal) | measured vertices px | inactive peak / top (max) | "
        "ms/frame |",
        "|---|---|---|---|---|---|",
    ]
    leak = lambda d: max(d.values(), default=0.0)  # noqa: E731
    for s, r in pairs:
        lines.append(
            f"| {s['case']} | {s['lm_rms']:.2f} → {_against(r['lm_rms'], r['lm_goal'])} "
            f"{y(r['lm_rms'] <= r['lm_goal'])} | "
            f"{s['v_rms']:.2f} → {_against(r['v_rms'], r['v_goal'])} {y(r['v_rms'] <= r['v_goal'])} | "
            f"{s['v_measured_rms']:.2f} → {r['v_measured_rms']:.2f} | "
            f"{leak(s['leak']):.2f} → {leak(r['leak']):.2f} {y(leak(r['leak']) <= 0.15)} | "
            f"{r['ms_ours']:.0f} → {r['ms_ref']:.0f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
