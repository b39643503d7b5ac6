"""Development check on real footage (not part of the test suite): ../shared/data/single_face.mp4.

The clip is neutral (frames 0–16), a smile/laugh (holds 22–67) and the start of its release.  The
issue's criterion: the mean of ``act_zygomatic_major_l`` and ``_r`` over frames 22–67 is at least
5× its mean over frames 0–14 and above 3σ of that neutral stretch.  Prints the numbers, writes
``docs/img/real_footage_actuations.png`` (the 7 group actuations and zygomatic major over time) and a
mouth-corner overlay ``docs/img/real_footage_mouth.png`` (tracked corners on frames 0, 40, 67).

    .venv/bin/python scripts/real_footage_check.py
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))

from solver.actuators import ACTUATOR_IDS, GROUP_NAMES, LANDMARK_NAMES, group_matrix  # noqa: E402
from solver.landmarks import load_landmarks  # noqa: E402
from solver.pipeline import run_conversion  # noqa: E402
from solver.report import Plot, canvas, write_png  # noqa: E402
from solver.video import read_frames  # noqa: E402

COLOURS = [(40, 40, 220), (30, 150, 30), (200, 90, 20), (20, 160, 200), (160, 40, 160), (90, 90, 90),
           (0, 120, 255)]


def lucas_kanade_corners(frames: list, points: np.ndarray, first: int) -> tuple[np.ndarray, np.ndarray]:
    """An independent track of ``points`` (OpenCV's pyramidal Lucas–Kanade, frame to frame from
    the landmark frame ``first``): (T, k, 2) positions and (T, k) whether that frame's step passed
    a forward–backward check (< 1 px; the chain goes on either way)."""
    grays = [cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) for bgr in frames]
    track = np.full((len(grays), len(points), 2), np.nan, np.float32)
    ok = np.zeros((len(grays), len(points)), bool)
    track[first], ok[first] = points, True
    params = dict(winSize=(15, 15), maxLevel=3,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    for order in (range(first + 1, len(grays)), range(first - 1, -1, -1)):
        prev = first
        for i in order:
            p0 = track[prev].reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(grays[prev], grays[i], p0, None, **params)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(grays[i], grays[prev], p1, None, **params)
            good = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((back - p0)[:, 0], axis=1) < 1.0)
            track[i], ok[i] = p1[:, 0], good
            prev = i
    return track, ok


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="issue 6's real-footage check")
    ap.add_argument("--quality", default=None, help="analysis preset (default: the pipeline's)")
    ap.add_argument("--no-images", action="store_true", help="print only")
    args = ap.parse_args(argv)
    video = DATA / "single_face.mp4"
    lm = load_landmarks(DATA / "single_face.landmarks.json")
    r = run_conversion(video, lm, quality=args.quality)
    print(f"quality: {r.quality}")
    a = r.actuations
    zyg = (a[:, ACTUATOR_IDS.index("zygomatic_major_l")] + a[:, ACTUATOR_IDS.index("zygomatic_major_r")]) / 2
    neutral, smile = zyg[(r.frames >= 0) & (r.frames <= 14)], zyg[(r.frames >= 22) & (r.frames <= 67)]
    ratio = smile.mean() / max(abs(neutral.mean()), 1e-12)
    three_sigma = neutral.mean() + 3 * neutral.std()
    ok = ratio >= 5 and smile.mean() > three_sigma
    print(f"zygomatic major (mean of _l, _r): frames 0-14 mean {neutral.mean():.4f} (sd {neutral.std():.4f}); "
          f"frames 22-67 mean {smile.mean():.3f}; ratio {ratio:.1f}x; 3-sigma bound {three_sigma:.4f}: "
          f"{'PASS' if ok else 'FAIL'}")
    print(f"frames failed: {r.frames_failed}; clipped actuations: {r.clipped_actuations}; timings {r.timings}")

    # Do the tracked mouth corners follow the real ones?  Against an independent Lucas–Kanade
    # track of the same two points (frames where its forward–backward check holds).
    corners = [LANDMARK_NAMES.index("mouth_corner_l"), LANDMARK_NAMES.index("mouth_corner_r")]
    start = int(np.flatnonzero(r.frames == lm.frame)[0])
    frames = [bgr for _, _, bgr in read_frames(video)]     # (decoded once: the track and the tiles)
    lk, lk_ok = lucas_kanade_corners(frames, r.landmarks_px[start, corners], lm.frame)
    lk, lk_ok = lk[r.frames], lk_ok[r.frames]
    dist = np.linalg.norm(r.landmarks_px[:, corners] - lk, axis=-1)
    moved = np.linalg.norm(lk - lk[start], axis=-1)
    print(f"mouth corners against Lucas-Kanade ({int(lk_ok.sum())}/{lk_ok.size} corner-frames pass its check): "
          f"mean {np.nanmean(dist[lk_ok]):.2f} px, 95th percentile {np.nanpercentile(dist[lk_ok], 95):.2f} px, "
          f"max {np.nanmax(dist[lk_ok]):.2f} px; the corners move up to {np.nanmax(moved[lk_ok]):.1f} px")
    if args.no_images:
        return 0 if ok else 1

    groups = a @ group_matrix().T
    img = canvas(960, 420)
    top = max(1.0, float(np.abs(groups).max()), float(zyg.max()))
    p = Plot(img, (90, 50, 600, 350), (0, r.frames[-1]), (-0.2, top * 1.05), title="single_face.mp4: muscle actuations",
             xlabel="video frame", ylabel="actuation")
    p.vspan(22, 67, (235, 245, 235), label="smile (22-67)")
    for g in range(groups.shape[1]):
        p.line(r.frames, groups[:, g], COLOURS[g], 2, label=f"group {g + 1}: {GROUP_NAMES[g + 1]}")
    p.line(r.frames, zyg, (0, 0, 0), 2, dashed=True, label="zygomatic major (l+r)/2")
    p.legend("outside")
    out = ROOT / "docs" / "img"
    write_png(out / "real_footage_actuations.png", img)

    tiles = []
    for index, bgr in enumerate(frames):
        if index in (0, 40, 67):
            row = int(np.flatnonzero(r.frames == index)[0])
            tile = bgr.copy()
            for k, (x, y) in enumerate(r.landmarks_px[row]):
                colour = (0, 0, 255) if k in corners else (0, 220, 255)
                cv2.circle(tile, (int(round(x)), int(round(y))), 3, colour, -1, cv2.LINE_AA)
            x0, y0 = (r.landmarks_px[0].min(0) - 50).astype(int)
            x1, y1 = (r.landmarks_px[0].max(0) + 50).astype(int)
            tile = cv2.resize(tile[max(y0, 0):y1, max(x0, 0):x1], None, fx=1.6, fy=1.6)
            cv2.putText(tile, f"frame {index}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
    h = min(t.shape[0] for t in tiles)
    write_png(out / "real_footage_mouth.png", np.hstack([t[:h] for t in tiles]))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
