"""Flow benchmark (thesis ch. 3, §7.1): ``solver.flow.estimate_flow`` against OpenCV's flows.

    .venv/bin/python benchmarks/bench_flow.py [--quick] [--no-write]

Runs ``../shared/tools/flowbench/flowbench.py`` (exact ground truth from images scikit-image ships:
the Middlebury-2014 motorcycle pair and synthetic expression warps of the astronaut face) with
``--plugin solver.flow:estimate_flow`` and, in the same run, DIS (ultrafast/fast/medium), Farneback,
DeepFlow and TV-L1 (``cv_dualtvl1_s05``; plain TV-L1 takes minutes a pair), at one and two threads.
A second, interleaved run (one process, one thread, DIS medium and every variant called in turn on
each pair) gives load-robust speed ratios and the speed/accuracy curve over pyramid levels and warps
per level.  Writes the
"flow" section of BENCHMARKS.md (``--no-write``: print only).  ``--quick``: one thread, no TV-L1,
one interleaved round.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FLOWBENCH = ROOT.parent / "shared" / "tools" / "flowbench" / "flowbench.py"
DATASETS = ["face_small", "face_large", "moto_small"]
GOALS = {"face_small": 0.10, "face_large": 0.15, "moto_small": 2.0}
SPEED_GOAL = 0.8     # × DIS medium, one thread
BASELINES = ["zero", "dis_ultrafast", "dis_fast", "dis_medium", "farneback", "deepflow", "cv_dualtvl1_s05"]
PLUGIN = "facs_flow"
DEFAULT_LABEL = "L5_w112"      # the CURVE entry equal to the defaults
# The estimation loop's face-box case (levels=4): the defaults and the alternatives worth a tracker option.
BOX_VARIANTS = [("defaults", {}), ("plain", dict(edge=None, drop_outside=False)),
                ("plain_drop", dict(edge=None)), ("edgefine", dict(edge=(0.5, 0.5, None)))]

# The tracker's call: a 640x360 frame (face_small rows 10:370, columns mirrored out to 640) and its
# 220x340 face box (x0, y0, x1, y1), with FaceTracker's own levels and options (TrackerOptions), plain
# windows and estimate_flow's defaults beside them.
ROI_BOX = (210, 10, 430, 350)


def _roi_variants():
    from solver.estimation import TrackerOptions
    t = TrackerOptions()
    from solver.pipeline import QUALITY_PRESETS
    candidates = ([("tracker", dict(t.flow_options))]
                  + [(f"preset {name}", dict(p["flow_options"])) for name, p in QUALITY_PRESETS.items()]
                  + [("plain", dict(edge=None)), ("defaults", {})])
    variants = []                 # each distinct call once (the tracker's defaults are `plain`)
    for label, opts in candidates:
        if all(opts != seen for _, seen in variants):
            variants.append((label, opts))
    return t.flow_levels, variants


def _roi_frame(x):
    """A face_small frame (or its ground truth / mask) as the tracker's 640x360 frame."""
    import cv2
    x = np.ascontiguousarray(x[10:370])
    return cv2.copyMakeBorder(x, 0, 0, 130, 640 - x.shape[1] - 130, cv2.BORDER_REFLECT101)


# Speed/accuracy curve: (label, levels, options).  Each is a flowbench plugin defined below.
CURVE = [
    ("L5_w111", 5, dict(warps=1)),
    ("L5_w112", 5, dict(warps=(1, 1, 2))),      # = defaults
    ("L5_w123", 5, dict(warps=(1, 2, 3))),
    ("L5_w223", 5, dict(warps=(2, 2, 3))),
    ("L5_w333", 5, dict(warps=3)),
    ("L4_w112", 4, dict(warps=(1, 1, 2))),
    ("L3_w112", 3, dict(warps=(1, 1, 2))),
    ("L5_w112_strided2", 5, dict(warps=(1, 1, 2), strided=2)),
    ("L5_w112_strided5", 5, dict(warps=(1, 1, 2), strided=5)),
    ("L5_w112_stride1", 5, dict(warps=(1, 1, 2), stride=1)),
    ("L5_w112_unstrided", 5, dict(warps=(1, 1, 2), strided=0)),
    ("L5_w112_nocal", 5, dict(warps=(1, 1, 2), correlation=False, misfit=False)),
    ("L5_w112_gausspyr", 5, dict(warps=(1, 1, 2), pyramid="gaussian", normalize=False)),
    ("L5_w112_sigma5", 5, dict(warps=(1, 1, 2), sigma=5.0)),
    ("L5_w112_plain", 5, dict(warps=(1, 1, 2), edge=None, drop_outside=False)),
    ("L5_w112_plain_drop", 5, dict(warps=(1, 1, 2), edge=None)),
    ("L5_w112_edgefine", 5, dict(warps=(1, 1, 2), edge=(0.5, 0.5, None))),
    ("L5_w112_edge1", 5, dict(warps=(1, 1, 2), edge=1.0)),
    ("L5_w112_nodrop", 5, dict(warps=(1, 1, 2), drop_outside=False)),
    ("L5_w122", 5, dict(warps=(1, 2, 2))),
    ("L5_w112_refine10", 5, dict(warps=(1, 1, 2), refine=10.0)),
]


def _make_variant(levels, options):
    def fn(prev, nxt):
        from solver.flow import estimate_flow
        return estimate_flow(prev, nxt, levels, **options)
    return fn


for _label, _levels, _opts in CURVE:       # importable as benchmarks.bench_flow:<label>
    globals()[_label] = _make_variant(_levels, _opts)


def _time_paired(reference, ref_args, name, fn, args, times, ratios, ref_name="dis_medium") -> None:
    """Paired design: a DIS medium call right before every call of a variant, so each ratio
    compares two calls made within ~50 ms of each other on the shared machine."""
    t0 = time.perf_counter()
    reference(*ref_args)
    t1 = time.perf_counter()
    fn(*args)
    t2 = time.perf_counter()
    times[ref_name].append(t1 - t0)
    times[name].append(t2 - t1)
    ratios[name].append((t2 - t1) / (t1 - t0))


def _interleaved_worker(out_path, rounds):
    """In one process at one thread: every CURVE variant called on each pair (order rotated each
    round), each call right after a DIS medium call on the same pair; the speed figure is the median
    of these paired ratios, so load changes on the shared machine cancel.
    Writes {dataset: {method: {"ms": median, "ratio": median paired ratio, "epe": mean EPE}}}."""
    import numpy as np
    import cv2
    cv2.setNumThreads(1)
    sys.path.insert(0, str(FLOWBENCH.parent))
    import flowbench as fb
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    methods = [("dis_medium", "u8", lambda a, b: dis.calc(a, b, None))]
    methods += [(lab, "f32", globals()[lab]) for lab, _, _ in CURVE]
    res = {}
    for d in DATASETS:
        ds = fb.DATASETS[d]()
        times = {m: [] for m, _, _ in methods}
        ratios = {m: [] for m, _, _ in methods}
        ratios["dis_medium"] = [1.0]
        epes = {m: [] for m, _, _ in methods}
        for p in ds.pairs:
            inp = {"u8": (p.i0, p.i1), "f32": (p.i0.astype(np.float32) / 255.0, p.i1.astype(np.float32) / 255.0)}
            for m, kind, fn in methods:          # warm-up call also gives the accuracy
                out = fn(*inp[kind])
                flow = np.asarray(out[0] if isinstance(out, tuple) else out, np.float64)
                e = np.sqrt(((flow - p.gt) ** 2).sum(-1))[p.mask]
                epes[m].append((e.sum(), e.size))
            reps = rounds * max(1, 8 // len(ds.pairs))        # single-pair sets: more rounds
            for r in range(reps):
                k = r % (len(methods) - 1)
                for m, kind, fn in methods[1 + k:] + methods[1:1 + k]:
                    _time_paired(methods[0][2], inp["u8"], m, fn, inp[kind], times, ratios)
        res[d] = {m: {"ms": 1000.0 * float(np.median(times[m])), "ratio": float(np.median(ratios[m])),
                      "epe": float(sum(a for a, _ in epes[m]) / sum(n for _, n in epes[m]))}
                  for m, _, _ in methods}
        print(f"interleaved {d} done", file=sys.stderr, flush=True)
    # The estimation loop's case: a ~250 px face box (256x256 centre crops of face_small), levels=4.
    from solver.flow import estimate_flow
    box = [("dis_medium", "u8", lambda a, b: dis.calc(a, b, None))]
    box += [(label, "f32", (lambda o: lambda a, b: estimate_flow(a, b, 4, **o))(opts)) for label, opts in BOX_VARIANTS]
    ds = fb.DATASETS["face_small"]()
    times = {m: [] for m, _, _ in box}
    epes = {m: [] for m, _, _ in box}
    ratios = {m: [] for m, _, _ in box}
    ratios["dis_medium"] = [1.0]
    for p in ds.pairs:
        cy, cx = slice(97, 353), slice(62, 318)
        i0, i1 = np.ascontiguousarray(p.i0[cy, cx]), np.ascontiguousarray(p.i1[cy, cx])
        inp = {"u8": (i0, i1), "f32": (i0.astype(np.float32) / 255.0, i1.astype(np.float32) / 255.0)}
        gt, mask = p.gt[cy, cx], p.mask[cy, cx]
        for m, kind, fn in box:
            out = fn(*inp[kind])
            flow = np.asarray(out[0] if isinstance(out, tuple) else out, np.float64)
            e = np.sqrt(((flow - gt) ** 2).sum(-1))[mask]
            epes[m].append((e.sum(), e.size))
        for r in range(4 * rounds):
            for m, kind, fn in box[1:]:
                _time_paired(box[0][2], inp["u8"], m, fn, inp[kind], times, ratios)
    res["face_box_256"] = {m: {"ms": 1000.0 * float(np.median(times[m])), "ratio": float(np.median(ratios[m])),
                               "epe": float(sum(a for a, _ in epes[m]) / sum(n for _, n in epes[m]))}
                           for m, _, _ in box}
    # The tracker's actual call: estimate_flow(synth, frame, levels, roi=box, **flow_options) on a
    # 640x360 frame with a 220x340 face box; DIS medium runs on the bare box (what it would have to do).
    x0, y0, x1, y1 = ROI_BOX
    roi_levels, roi_variants = _roi_variants()
    roi_m = [("dis_medium_box", "u8box", lambda a, b: dis.calc(a, b, None))]
    roi_m += [(label, "f32", (lambda o: lambda a, b: estimate_flow(a, b, roi_levels, roi=ROI_BOX, **o)[0][y0:y1, x0:x1])(opts))
              for label, opts in roi_variants]
    times = {m: [] for m, _, _ in roi_m}
    epes = {m: [] for m, _, _ in roi_m}
    ratios = {m: [] for m, _, _ in roi_m}
    ratios["dis_medium_box"] = [1.0]
    for p in ds.pairs:
        i0, i1 = _roi_frame(p.i0), _roi_frame(p.i1)
        inp = {"u8box": (np.ascontiguousarray(i0[y0:y1, x0:x1]), np.ascontiguousarray(i1[y0:y1, x0:x1])),
               "f32": (i0.astype(np.float32) / 255.0, i1.astype(np.float32) / 255.0)}
        gt, mask = _roi_frame(p.gt)[y0:y1, x0:x1], _roi_frame(p.mask.astype(np.uint8))[y0:y1, x0:x1] > 0
        for m, kind, fn in roi_m:
            out = fn(*inp[kind])
            e = np.sqrt(((np.asarray(out, np.float64) - gt) ** 2).sum(-1))[mask]
            epes[m].append((e.sum(), e.size))
        for r in range(4 * rounds):
            for m, kind, fn in roi_m[1:]:
                _time_paired(roi_m[0][2], inp["u8box"], m, fn, inp[kind], times, ratios, "dis_medium_box")
    res["face_roi"] = {m: {"ms": 1000.0 * float(np.median(times[m])), "ratio": float(np.median(ratios[m])),
                           "epe": float(sum(a for a, _ in epes[m]) / sum(n for _, n in epes[m]))}
                       for m, _, _ in roi_m}
    with open(out_path, "w") as f:
        json.dump(res, f)


def run_interleaved(rounds):
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tf:
        out = tf.name
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               FLOWBENCH_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    env.setdefault("MALLOC_MMAP_THRESHOLD_", str(64 << 20))     # as flowbench does for its workers
    env.setdefault("MALLOC_TRIM_THRESHOLD_", str(256 << 20))
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--_interleaved", out, "--rounds", str(rounds)],
                   cwd=str(ROOT), env=env, check=True)
    with open(out) as f:
        res = json.load(f)
    os.unlink(out)
    return res


def run_flowbench(methods, plugins, threads, datasets, extra=()):
    """Run flowbench in a subprocess (repo root on PYTHONPATH); returns its merged JSON."""
    if not FLOWBENCH.exists():
        raise SystemExit(f"flowbench not found at {FLOWBENCH}")
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tf:
        out = tf.name
    cmd = [sys.executable, str(FLOWBENCH), "--threads", threads, "--datasets", ",".join(datasets),
           "--json", out, *extra]
    if methods:
        cmd += ["--method", ",".join(methods)]
    for spec, name in plugins:
        cmd += ["--plugin", spec, "--plugin-name", name]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    subprocess.run(cmd, cwd=str(ROOT), env=env, check=True, stdout=subprocess.DEVNULL)
    with open(out) as f:
        res = json.load(f)
    os.unlink(out)
    return res


def _fmt(x, nd=3):
    return "-" if x is None else f"{x:.{nd}f}"


def main_table(res, threads):
    lines = []
    for d in DATASETS:
        info = res["datasets"][d]
        lines.append(f"#### {d} — {info['desc']} ({info['h']}×{info['w']}, {info['npairs']} pair(s), "
                     f"|gt| mean {info['gt_mean']:.2f} px, max {info['gt_max']:.1f} px)")
        lines.append("")
        hdr = "| method | EPE px | >1px % | " + " | ".join(f"ms {t}T" for t in threads) + " | × DIS medium 1T |"
        lines += [hdr, "|" + "---|" * (4 + len(threads))]
        dis = res["results"]["dis_medium"][d].get("ms_1T")
        for m, per in res["results"].items():
            r = per[d]
            if "error" in r:
                lines.append(f"| {m} | error: {r['error'][:60]} |")
                continue
            ms = " | ".join(_fmt(r.get(f"ms_{t}T"), 1) for t in threads)
            ratio = r.get("ms_1T", 0) / dis if dis else None
            name = f"**{m}** (ours)" if m == PLUGIN else m
            lines.append(f"| {name} | {r['epe']:.3f} | {r['gt1']:.1f} | {ms} | {_fmt(ratio, 2)} |")
        lines.append("")
    return "\n".join(lines)


def goals_table(res, inter):
    ours, dis = res["results"][PLUGIN], res["results"]["dis_medium"]
    lines = ["| set | EPE ours | goal | DIS medium EPE | time ours / DIS medium, interleaved (1T) | "
             "same, flowbench sequential (1T) | goal | met |", "|---|---|---|---|---|---|---|---|"]
    for d in DATASETS:
        seq = ours[d]["ms_1T"] / dis[d]["ms_1T"]
        il = inter[d][DEFAULT_LABEL]["ratio"] if inter else seq
        e_ok, s_ok = ours[d]["epe"] <= GOALS[d], il <= SPEED_GOAL
        lines.append(f"| {d} | {ours[d]['epe']:.3f} | ≤ {GOALS[d]:.2f} | {dis[d]['epe']:.3f} | {il:.2f} | {seq:.2f} | "
                     f"≤ {SPEED_GOAL} | {'yes' if e_ok and s_ok else 'no'} "
                     f"(EPE {'ok' if e_ok else 'missed'}, speed {'ok' if s_ok else 'missed'}) |")
    return "\n".join(lines)


def calibration_table(res):
    ours = res["results"][PLUGIN]
    lines = ["| set | pixels inside predicted 95% ellipse | Spearman ρ(predicted σ, |error|) | target |",
             "|---|---|---|---|"]
    for d in DATASETS:
        r = ours[d]
        target = "85–99 %, ρ ≥ 0.5" if d.startswith("face") else "reported only"
        lines.append(f"| {d} | {r.get('cov95', float('nan')):.1f} % | {r.get('cov_spearman', float('nan')):.2f} | {target} |")
    return "\n".join(lines)


def curve_table(inter):
    lines = ["| variant | levels | options | " + " | ".join(f"EPE {d}" for d in DATASETS)
             + " | " + " | ".join(f"ms {d}" for d in DATASETS) + " | " + " | ".join(f"× DIS {d}" for d in DATASETS) + " |",
             "|" + "---|" * (3 + 3 * len(DATASETS))]
    for label, levels, opts in [("dis_medium", "–", {"OpenCV": "preset MEDIUM"})] + CURVE:
        r = {d: inter[d][label] for d in DATASETS}
        epe = " | ".join(f"{r[d]['epe']:.3f}" for d in DATASETS)
        ms = " | ".join(f"{r[d]['ms']:.1f}" for d in DATASETS)
        rat = " | ".join(f"{r[d]['ratio']:.2f}" for d in DATASETS)
        o = ", ".join(f"{k}={v}" for k, v in opts.items())
        name = f"**{label}** (defaults)" if label == DEFAULT_LABEL else label
        lines.append(f"| {name} | {levels} | {o} | {epe} | {ms} | {rat} |")
    return "\n".join(lines)


def box_table(inter):
    r = inter["face_box_256"]
    lines = ["| method | options | EPE px | ms | × DIS medium |", "|---|---|---|---|---|",
             f"| dis_medium | preset MEDIUM | {r['dis_medium']['epe']:.3f} | {r['dis_medium']['ms']:.1f} | 1.00 |"]
    for label, opts in BOX_VARIANTS:
        o = ", ".join(f"{k}={v}" for k, v in opts.items()) or "defaults"
        lines.append(f"| estimate_flow(levels=4) {label} | {o} | {r[label]['epe']:.3f} | {r[label]['ms']:.1f} | "
                     f"{r[label]['ratio']:.2f} |")
    lines.append("")
    lines.append("256×256 centre crops of the face_small pairs (the face box of a 640×360 frame is "
                 "~250 px); `FaceTracker` passes `TrackerOptions.flow_options` to `estimate_flow`.")
    r = inter["face_roi"]
    x0, y0, x1, y1 = ROI_BOX
    roi_levels, roi_variants = _roi_variants()
    lines += ["", f"The tracker's own call, `estimate_flow(synth, frame, {roi_levels}, roi=box, **TrackerOptions.flow_options)`: 640×360 frames "
              f"(face_small rows 10:370, columns mirrored out to 640) with a {x1 - x0}×{y1 - y0} box; DIS medium "
              "computes the flow of the bare box (the same crop); EPE inside the box.", "",
              "| method | options | EPE px (box) | ms | × DIS medium on the box |", "|---|---|---|---|---|",
              f"| dis_medium on the {x1 - x0}×{y1 - y0} crop | preset MEDIUM | {r['dis_medium_box']['epe']:.3f} | "
              f"{r['dis_medium_box']['ms']:.1f} | 1.00 |"]
    for label, opts in roi_variants:
        o = ", ".join(f"{k}={v}" for k, v in opts.items()) or "defaults"
        lines.append(f"| estimate_flow(levels={roi_levels}, roi=box) {label} | {o} | {r[label]['epe']:.3f} | {r[label]['ms']:.1f} | "
                     f"{r[label]['ratio']:.2f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one thread, no TV-L1, 1 interleaved round")
    ap.add_argument("--no-write", action="store_true", help="print, do not write BENCHMARKS.md")
    ap.add_argument("--rounds", type=int, default=3, help="paired timing rounds per pair")
    ap.add_argument("--_interleaved", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    if a._interleaved:
        _interleaved_worker(a._interleaved, a.rounds)
        return 0
    from benchmarks._report import machine_line, write_section
    from solver.flow import DEFAULTS

    threads = ["1"] if a.quick else ["1", "2"]
    methods = [m for m in BASELINES if not (a.quick and m.startswith("cv_dualtvl1"))]
    print("flowbench run ...", file=sys.stderr, flush=True)
    res = run_flowbench(methods, [("solver.flow:estimate_flow", PLUGIN)], ",".join(threads), DATASETS)
    print("interleaved timing ...", file=sys.stderr, flush=True)
    inter = run_interleaved(1 if a.quick else a.rounds)
    md = [f"{machine_line()}; the machine is shared (other jobs were running), so only ratios measured "
          f"side by side mean anything.  `{PLUGIN}` = `solver.flow:estimate_flow` with its defaults "
          f"(levels=5, {', '.join(f'{k}={v}' for k, v in DEFAULTS.items())}).", "",
          "Two timings: **interleaved** — one process at one thread; every call of a variant is paired "
          "with a DIS medium call made just before it on the same pair, and the ratio is the median of "
          "these paired ratios (ms: medians of the calls), so load changes on the shared machine cancel; "
          "**flowbench** — flowbench's own sequential timing (each method's calls together, medians), "
          "which drifts with the load on a shared machine.", "",
          "### Goals", "", goals_table(res, inter), "", "### Calibration of the covariance (flowbench)", "",
          calibration_table(res), "",
          "### Speed/accuracy over levels and warps per level (interleaved, one thread)", "",
          "Warps are per level, finest first (the last value repeats for coarser levels).  By default the "
          "three finest levels sum windows and solve two pyramid levels coarser (every 4th pixel, "
          "`stride=2`; at most on the coarsest grid); `strided2`/`strided5`: the two finest / all levels "
          "do; `stride1`: one level coarser (every 2nd pixel); `unstrided`: every pixel; `nocal`: no correlation-area and misfit terms (faster, "
          "covariance over-confident); `gausspyr`: Gaussian instead of Laplacian pyramid; `plain`: the plain "
          "tent window on every level and out-of-frame constraints kept (the defaults before the edge-aware "
          "window); `plain_drop`: tent windows, out-of-frame constraints dropped; `edgefine`: edge-aware "
          "(σr = 0.5) on the two finest levels only; `edge1`: σr = 1 on every level; `nodrop`: the default "
          "edge-aware windows with out-of-frame constraints kept; `refine10`: the defaults, then a variational "
          "refinement (α = 10, `accurate`'s).", "",
          curve_table(inter), "",
          "### The estimation loop's case: a 256×256 face box (interleaved, one thread)", "",
          box_table(inter), "",
          "### All methods (flowbench, same run)", "", main_table(res, threads)]
    text = "\n".join(md)
    print(text)
    if not a.no_write:
        write_section("flow", "## Optical flow (ch. 3)\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
