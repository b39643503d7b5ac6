"""End-to-end speed of ``./facsplus convert`` (issue: ≥ 60 frames/s on this 2-core machine).

A 640×360 clip of at least 470 frames is made by playing the real clip (../shared/data) forwards and
backwards; the whole command (start-up, decode, flow in the face box, estimation, keyframes, save)
runs in a fresh process with 1 and with 2 threads, for each quality preset, ``--repeats`` times in
interleaved rounds (the median run is reported).  Reported: frames/s, peak memory, time by stage
(from the JSON timings) and, measured in the same run on the same frames, OpenCV DIS medium alone
on the full frames, as a ratio.

    .venv/bin/python benchmarks/bench_convert.py [--frames 480] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))
from benchmarks._report import machine_line, write_section  # noqa: E402
from solver.pipeline import DEFAULT_QUALITY, QUALITY_PRESETS  # noqa: E402
from solver.video import probe_video, read_frames  # noqa: E402


def make_long_clip(path: Path, n_frames: int) -> int:
    info = probe_video(SHARED / "single_face.mp4")
    frames = [f for _, _, f in read_frames(info.path)]
    fps = info.fps
    order = []
    while len(order) < n_frames:  # ping-pong keeps the motion continuous at the joins
        order += list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
    order = order[:n_frames]
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for i in order:
        vw.write(frames[i])
    vw.release()
    return len(order)


def face_size_px(landmarks: Path) -> float:
    """The fitted face's larger side in the clip's pixels (what ``max_face_px`` caps)."""
    from solver.estimation import WorkingScale
    from solver.facemodel import generic_face
    from solver.landmarks import load_landmarks
    from solver.placement import fit_face
    lm = load_landmarks(landmarks)
    placement = fit_face(generic_face(), lm.points, lm.image_size, frame=lm.frame)
    return WorkingScale(placement, None).face_px


def dis_medium_seconds(path: Path, threads: int) -> float:
    code = f"""
import cv2, time, sys
cv2.setNumThreads({threads})
cap = cv2.VideoCapture({str(path)!r}); frames = []
while True:
    ok, f = cap.read()
    if not ok: break
    frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
t0 = time.perf_counter()
for a, b in zip(frames, frames[1:]):
    dis.calc(a, b, None)
print(time.perf_counter() - t0)
"""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def run_convert(video: Path, landmarks: Path, out_dir: Path, threads: int, quality: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads),
               MKL_NUM_THREADS=str(threads), FACSPLUS_THREADS=str(threads),
               FACSPLUS_CACHE_DIR=str(out_dir / "cache"), FACSPLUS_QUALITY=quality)
    stem = out_dir / f"{quality}_t{threads}"
    cmd = [sys.executable, str(ROOT / "scripts" / "run_cli.py"), "convert", str(video),
           "--landmarks", str(landmarks), "--out", f"{stem}.blend", "--csv", f"{stem}.csv",
           "--json", f"{stem}.json", "--quiet"]
    subprocess.run(cmd[:4] + ["--end", "3"] + cmd[4:], env=env, check=True)  # warm the model cache
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err)
        # wait4: this run's own peak RSS (RUSAGE_CHILDREN would be the largest child so far).
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            raise SystemExit(f"convert failed ({proc.returncode}): {err.read().decode().strip()}")
    peak_kb = usage.ru_maxrss
    meta = json.loads(Path(f"{stem}.json").read_text())
    # The real clip's smile (frames 22-67 against the neutral 0-14, issue 6's check) in this run.
    from solver.outputs import read_csv
    cols = read_csv(Path(f"{stem}.csv"))
    zyg = (cols["act_zygomatic_major_l"] + cols["act_zygomatic_major_r"]) / 2
    return {"wall": wall, "peak_mb": peak_kb / 1024, "timings": meta["timings_s"],
            "frames": meta["range"][1] - meta["range"][0] + 1,
            "smile_ratio": float(zyg[22:68].mean() / max(zyg[0:15].mean(), 1e-9))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=480)
    ap.add_argument("--no-write", action="store_true", help="print the table only")
    ap.add_argument("--repeats", type=int, default=3,
                    help="interleaved runs of each configuration; the median run is reported")
    args = ap.parse_args(argv)
    configs = [(q, t) for t in (1, 2) for q in ("fast", "accurate")]
    with tempfile.TemporaryDirectory(prefix="facsplus_bench_") as tmp:
        tmp = Path(tmp)
        video = tmp / "long.mp4"
        n = make_long_clip(video, args.frames)
        landmarks = SHARED / "single_face.landmarks.json"
        runs = {c: [] for c in configs}
        dis = {t: [] for t in (1, 2)}
        # Rounds over every configuration, so a slow spell of the shared machine hits all of them.
        for _ in range(max(1, args.repeats)):
            for t in (1, 2):
                dis[t].append(dis_medium_seconds(video, t))
            for quality, threads in configs:
                r = run_convert(video, landmarks, tmp, threads, quality)
                runs[(quality, threads)].append(r)
                print(f"{quality} {threads} threads: {r['frames'] / r['wall']:.1f} frames/s", flush=True)
        rows = []
        for quality, threads in configs:
            rs = sorted(runs[(quality, threads)], key=lambda r: r["wall"])
            r = rs[len(rs) // 2]
            r["fps_range"] = (rs[-1]["frames"] / rs[-1]["wall"], rs[0]["frames"] / rs[0]["wall"])
            rows.append((quality, threads, r, float(np.median(dis[threads]))))
    clip_face_px = round(face_size_px(SHARED / "single_face.landmarks.json"))
    fast_px = min(float(QUALITY_PRESETS["fast"]["max_face_px"]), clip_face_px)
    lines = [f"### End to end: `./facsplus convert` on a 640×360 clip of {n} frames "
             "(the real clip played forwards and backwards)", "", machine_line(), "",
             "| quality | threads | frames/s (wall, whole command; median, range) | peak RSS MB | decode s | flow s | estimation s "
             "| keyframes s | save s | total in-process s | tracking ms/frame (synthesis + flow / rest) "
             "| DIS medium alone s (same frames) | convert / DIS | smile: zygomatic 22–67 / 0–14 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for quality, threads, r, dis in rows:
        t = r["timings"]
        lo, hi = r["fps_range"]
        label = f"{quality} (default)" if quality == DEFAULT_QUALITY else quality
        lines.append(f"| {label} | {threads} | {r['frames'] / r['wall']:.1f} ({lo:.1f}–{hi:.1f}) | {r['peak_mb']:.0f} | {t['decode']:.2f} "
                     f"| {t['flow']:.2f} | {t['estimation']:.2f} | {t['keyframes']:.2f} | {t['save']:.2f} "
                     f"| {t['total']:.2f} | {1000 * t['flow'] / r['frames']:.1f} / {1000 * t['estimation'] / r['frames']:.1f} "
                     f"| {dis:.2f} | {r['wall'] / dis:.2f} | {r['smile_ratio']:.0f}× |")
    lines += ["", f"Each configuration ran {max(1, args.repeats)} times, interleaved round by round; the "
              "row is the median run (its stage times), the range the slowest and fastest. "
              "Wall time includes process start-up, `import bpy`, the cached model load, placement "
              "and writing .blend, CSV and JSON. *flow s* counts each analysis-by-synthesis pass's "
              "synthesis warp and flow in the face box; *estimation s* the rest of the tracker "
              "(𝓜, robust pose, Kalman/IRLS correction, LQR, outputs). Goal: ≥ 60 frames/s end to end.",
              "",
              "*quality* is `$FACSPLUS_QUALITY` (`solver.pipeline.QUALITY_PRESETS`): `fast` (the "
              f"default) runs one analysis-by-synthesis pass a frame with the face analysed at {fast_px:g} px "
              f"(frames downscaled ×{fast_px / clip_face_px:.2f} in the decoder thread, counted in *decode s*); "
              f"`accurate` up to {QUALITY_PRESETS['accurate']['iterations']} passes, until one moves the "
              f"estimate less than {QUALITY_PRESETS['accurate']['iteration_tol_px']:g} px, at full resolution "
              f"(this clip's face is {clip_face_px:g} px tall, under its "
              f"{QUALITY_PRESETS['accurate']['max_face_px']:g} px cap) and one more for the reported "
              "displacements (`residual_pass`; counted in *flow s*).  "
              "The last column is issue 6's real-footage check (≥ 5× required).",
              "", f"Load average when the runs ended: {os.getloadavg()[0]:.1f} (shared machine)."]
    md = "\n".join(lines)
    print(md)
    if not args.no_write:
        write_section("convert", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
