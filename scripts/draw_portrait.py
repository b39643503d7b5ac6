"""Draw the generic FACS+ face (front and side) for the README: regions coloured, muscles drawn,
landmarks and fixed nodes marked.  Dev-only script, OpenCV drawing (no matplotlib).

    .venv/bin/python scripts/draw_portrait.py [--out docs/img] [--labels]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solver.actuators import REGION_NAMES  # noqa: E402
from solver.facemodel import generic_face  # noqa: E402
from solver.report import write_png  # noqa: E402

SCALE = 4.0          # px per mm
MARGIN = 30.0        # mm


def _palette(n: int) -> np.ndarray:
    """Distinct, light colours (BGR) — golden-ratio hues so neighbouring indices differ."""
    hsv = np.zeros((n, 1, 3), np.uint8)
    hsv[:, 0, 0] = (np.arange(n) * 0.61803398875 * 180) % 180
    hsv[:, 0, 1] = 90 + (np.arange(n) * 37) % 70
    hsv[:, 0, 2] = 235
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[:, 0, :].astype(int)


MUSCLE_COLOURS = {"linear": (40, 40, 200), "sphincter": (160, 30, 160), "jaw": (20, 120, 20)}


def _save(path: Path, img: np.ndarray) -> None:
    write_png(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def draw(view: str, labels: bool = False) -> np.ndarray:
    m = generic_face()
    V = m.vertices
    if view == "front":
        u, v, depth = V[:, 0], V[:, 1], V[:, 2]
        proj = lambda p: np.c_[p[..., 0], p[..., 1]]  # noqa: E731
    else:  # side: seen from the subject's left (+x), face looking right
        u, v, depth = V[:, 2], V[:, 1], V[:, 0]
        proj = lambda p: np.c_[p[..., 2], p[..., 1]]  # noqa: E731
    extra = proj(m.jaw_pivot[None]) if view == "side" else np.c_[u, v][:1]
    lo = np.minimum([u.min(), v.min()], extra.min(axis=0)) - MARGIN
    hi = np.maximum([u.max(), v.max()], extra.max(axis=0)) + MARGIN
    W, H = ((hi - lo) * SCALE).astype(int)

    def px(p2):
        p2 = np.atleast_2d(p2)
        return np.c_[(p2[:, 0] - lo[0]) * SCALE, (hi[1] - p2[:, 1]) * SCALE]

    img = np.full((H, W, 3), 255, np.uint8)
    pal = _palette(len(REGION_NAMES))
    P2 = px(np.c_[u, v])
    # painter's order: far triangles first (matters for the side view)
    order = np.argsort(depth[m.triangles].mean(axis=1))
    # Lambert shading so the relief (brow, nose, lips, chin) reads in the picture
    n = np.cross(V[m.triangles[:, 1]] - V[m.triangles[:, 0]], V[m.triangles[:, 2]] - V[m.triangles[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    light = np.array([0.8, 0.3, 0.5]) if view == "side" else np.array([-0.35, 0.45, 0.82])
    shade = 0.45 + 0.55 * np.abs(n @ (light / np.linalg.norm(light)))
    for t in order:
        tri = m.triangles[t]
        col = pal[m.triangle_region[t]]
        col = (col * shade[t]).astype(int)
        pts = np.round(P2[tri] * 16).astype(np.int32)
        cv2.fillPoly(img, [pts], tuple(int(c) for c in col), lineType=cv2.LINE_AA, shift=4)
        cv2.polylines(img, [pts], True, tuple(int(c * 0.8) for c in col), 1, lineType=cv2.LINE_AA, shift=4)
    # muscles: origin (square) -> insertion (dot), sphincters as chains
    for mu in m.muscles:
        col = MUSCLE_COLOURS[mu.kind]
        path = px(proj(mu.path))
        if view == "side" and mu.origin[0] < -1e-6:
            continue  # draw one side only in profile
        cv2.polylines(img, [np.round(path * 16).astype(np.int32)], mu.kind == "sphincter" and
                      mu.id.startswith("orbicularis_oculi"), col, 2, lineType=cv2.LINE_AA, shift=4)
        o = px(proj(mu.origin[None]))[0]
        i = px(proj(mu.insertion[None]))[0]
        cv2.rectangle(img, tuple((o - 3).astype(int)), tuple((o + 3).astype(int)), col, -1)
        cv2.circle(img, tuple(i.astype(int)), 4, col, -1, lineType=cv2.LINE_AA)
    # fixed nodes and landmarks
    for i in np.flatnonzero(m.fixed):
        cv2.circle(img, tuple(P2[i].astype(int)), 3, (0, 0, 0), -1, lineType=cv2.LINE_AA)
    for name, i in m.landmarks.items():
        c = tuple(P2[i].astype(int))
        cv2.drawMarker(img, c, (0, 160, 0), cv2.MARKER_CROSS, 14, 2, cv2.LINE_AA)
    if view == "front":
        cn = px(m.coarse_nodes[:, :2])
        for tri in m.coarse_triangles:
            overlay = img.copy()
            cv2.polylines(overlay, [np.round(cn[tri] * 16).astype(np.int32)], True, (120, 80, 30), 1,
                          lineType=cv2.LINE_AA, shift=4)
            img[:] = cv2.addWeighted(overlay, 0.6, img, 0.4, 0)
        for k, c in enumerate(cn):
            col = (0, 0, 0) if m.coarse_fixed[k] else (90, 60, 20)
            cv2.circle(img, tuple(c.astype(int)), 5 if m.coarse_fixed[k] else 3, col, -1, lineType=cv2.LINE_AA)
            if labels:
                cv2.putText(img, str(k), tuple((c + 4).astype(int)), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                            (0, 0, 0), 1, cv2.LINE_AA)
    # pivot and the midline profile in the side view
    if view == "side":
        mid = np.flatnonzero(V[:, 0] == 0)
        mid = mid[np.argsort(-V[mid, 1])]
        # the seam's two copies coincide; keep the profile a simple curve
        prof = px(np.c_[V[mid, 2], V[mid, 1]])
        cv2.polylines(img, [np.round(prof * 16).astype(np.int32)], False, (0, 0, 0), 2, cv2.LINE_AA, shift=4)
        pv = px(proj(m.jaw_pivot[None]))[0]
        cv2.drawMarker(img, tuple(pv.astype(int)), (20, 120, 20), cv2.MARKER_TILTED_CROSS, 16, 2)
    # legend
    items = [("linear muscle: origin (square) -> insertion", MUSCLE_COLOURS["linear"], "line"),
             ("sphincter (chain)", MUSCLE_COLOURS["sphincter"], "line"),
             ("landmark", (0, 160, 0), "cross"), ("fixed node", (0, 0, 0), "dot")]
    if view == "front":
        items.append(("coarse mesh on region centroids", (120, 80, 30), "line"))
    else:
        items.append(("jaw pivot -> chin", MUSCLE_COLOURS["jaw"], "line"))
    for k, (label, col, kind) in enumerate(items):
        y0 = 46 + 18 * k
        if kind == "line":
            cv2.line(img, (12, y0), (32, y0), col, 2, cv2.LINE_AA)
        elif kind == "cross":
            cv2.drawMarker(img, (22, y0), col, cv2.MARKER_CROSS, 12, 2)
        else:
            cv2.circle(img, (22, y0), 3, col, -1, cv2.LINE_AA)
        cv2.putText(img, label, (40, y0 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
    title = {"front": "FACS+ generic face - front", "side": "FACS+ generic face - left profile"}[view]
    cv2.putText(img, title, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{len(V)} vertices, {len(m.triangles)} triangles, 80 regions, 36 muscles, "
                f"{int(m.fixed.sum())} fixed", (10, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    return img


def draw_fit(video: Path, landmarks_json: Path, zoom: int = 2) -> np.ndarray:
    """The generic face fitted (§5.2) to frame F of a real clip: region borders, linear muscles,
    landmark targets (red) — both from the hand landmarks and from automatic (Haar) placement."""
    import json

    from solver.placement import detect_landmarks, fit_face

    spec = json.loads(Path(landmarks_json).read_text())
    cap = cv2.VideoCapture(str(video))
    cap.set(cv2.CAP_PROP_POS_FRAMES, int(spec["frame"]))
    ok, frame = cap.read()
    cap.release()
    if not ok:
        raise SystemExit(f"cannot decode frame {spec['frame']} of {video}")
    m = generic_face()
    T, reg = m.triangles, m.triangle_region
    E = np.r_[T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]
    R = np.r_[reg, reg, reg]
    key = np.sort(E, axis=1)
    u, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    # region borders: edges whose two triangles lie in different regions, plus the open boundary
    first = np.full(len(u), -1)
    border = np.zeros(len(u), bool)
    for e, r in zip(inv, R):
        if first[e] < 0:
            first[e] = r
        elif first[e] != r:
            border[e] = True
    border |= cnt == 1
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    panels = []
    for title, points in (("hand landmarks", spec["points"]), ("automatic (Haar) landmarks", detect_landmarks(gray))):
        pl = fit_face(m, points, spec["image_size"], frame=spec["frame"])
        P = (pl.project(pl.vertices) + 0.5) * zoom - 0.5
        img = cv2.resize(frame, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_CUBIC)
        for a, b in u[border]:
            cv2.line(img, tuple(np.round(P[a] * 4).astype(int)), tuple(np.round(P[b] * 4).astype(int)),
                     (80, 255, 80), 1, cv2.LINE_AA, shift=2)
        for mu in m.muscles:
            if mu.kind == "linear":
                q = (pl.project(np.array([mu.origin, mu.insertion])) + 0.5) * zoom
                cv2.line(img, tuple(q[0].astype(int)), tuple(q[1].astype(int)), (255, 120, 0), 1, cv2.LINE_AA)
        for x, y in points.values():
            cv2.circle(img, (int((x + 0.5) * zoom), int((y + 0.5) * zoom)), 4, (0, 0, 255), -1, cv2.LINE_AA)
        x0, y0, x1, y1 = (np.array(pl.bbox(margin_px=10)) * zoom)
        crop = img[y0:y1, x0:x1].copy()
        cv2.putText(crop, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(crop)
    h = min(p.shape[0] for p in panels)
    return np.hstack([p[:h] for p in panels])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"))
    ap.add_argument("--labels", action="store_true", help="number the coarse nodes (region index)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for view in ("front", "side"):
        _save(out / f"portrait_{view}.png", draw(view, args.labels))
        print(out / f"portrait_{view}.png")
    # the fit on the project's real development clip, when it is there (not shipped to users)
    shared = ROOT.parent / "shared" / "data"
    video, lm = shared / "single_face.mp4", shared / "single_face.landmarks.json"
    if video.exists() and lm.exists():
        _save(out / "portrait_fit.png", draw_fit(video, lm))
        print(out / "portrait_fit.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
