"""``facsplus report``: the thesis's analysis figures from a result, drawn with OpenCV (ch. 6, 7).

* ``deformation_<class>_<k>.png`` — Figures 6-2 to 6-5: observed deformation versus a FACS-style
  linear ramp of the library expression's static response ``U e`` (the CANDIDE/graphics practice
  the thesis compares with): time × face-height surface plots (mean displacement per horizontal
  band of the face, forehead at the top) for the ramp, the observation and their difference, plus
  the spatial pattern on the face at the peak.
* ``groups.png`` — Figures 6-6, 6-7: the 7 group actuations over time, phases shaded, with the
  exponential fits of application and release of every active group.
* ``features.png`` — Figure 7-5: feature vectors (peak actuations) per class of the database, with
  the clip's own events overlaid.

matplotlib is not available inside Blender, so :class:`Plot` is a small OpenCV plotting helper
(axes, nice ticks, dashed lines, legends, bars, heat maps).
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path
import sys

import numpy as np

from .actuators import ACTUATOR_IDS, GROUP_NAMES, N_ACTUATORS, expression_actuations, group_matrix
from .analysis import Event, detect_events, fit_phases

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
GREY = (150, 150, 150)
LIGHT = (235, 235, 235)
# Tableau-like palette in BGR (readable on white, distinguishable in print)
PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
           (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]
PHASE_COLOURS = {"application": (225, 240, 255), "release": (235, 250, 230),
                 "relaxation": (245, 235, 240)}
FONT = None


def _cv2():
    import cv2
    return cv2


def nice_ticks(lo: float, hi: float, n: int = 6) -> np.ndarray:
    """Round tick values (1, 2, 2.5, 5 × 10^k steps) covering [lo, hi]."""
    if not math.isfinite(lo) or not math.isfinite(hi) or hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw), default=10 * mag)
    start = math.ceil(lo / step - 1e-9) * step
    return np.arange(start, hi + 1e-9 * step, step)


def _fmt(v: float, step: float) -> str:
    digits = max(0, -int(math.floor(math.log10(step))) if step > 0 else 0)
    if step * 10 ** digits % 1 > 1e-6:
        digits += 1
    return f"{v:.{digits}f}"


def text(img, s: str, org, scale=0.5, colour=BLACK, thickness=1, anchor="lb"):
    """Draw text with an anchor: first letter l/c/r (horizontal), second t/m/b (vertical)."""
    cv2 = _cv2()
    (w, h), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    x, y = org
    x -= {"l": 0, "c": w / 2, "r": w}[anchor[0]]
    y += {"t": h, "m": h / 2, "b": 0}[anchor[1]]
    cv2.putText(img, s, (int(round(x)), int(round(y))), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                thickness, cv2.LINE_AA)
    return w, h


def vertical_text(img, s: str, org, scale=0.5, colour=BLACK, thickness=1, anchor="cm"):
    """Text rotated 90° counter-clockwise (reads bottom to top), anchored like :func:`text`."""
    cv2 = _cv2()
    (w, h), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    tile = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(tile, s, (2, h + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness,
                cv2.LINE_AA)
    tile = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)
    th, tw = tile.shape[:2]
    x, y = org
    x0 = int(round(x - {"l": 0, "c": tw / 2, "r": tw}[anchor[0]]))
    y0 = int(round(y - {"t": 0, "m": th / 2, "b": th}[anchor[1]]))
    H, W = img.shape[:2]
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + tw, W), min(y0 + th, H)
    if xb > xa and yb > ya:
        sub = tile[ya - y0:yb - y0, xa - x0:xb - x0]
        region = img[ya:yb, xa:xb]
        np.minimum(region, sub, out=region)     # dark text over any background
    return tw, th


def _want(ticks) -> bool:
    """True for ``True`` or a non-empty sequence of tick values."""
    if ticks is True:
        return True
    return ticks is not None and ticks is not False and len(np.atleast_1d(ticks)) > 0


class Plot:
    """An axes rectangle inside an image: data→pixel mapping, ticks, lines, legend.

    ``rect = (x0, y0, x1, y1)`` in pixels of ``img``; ``xlim``/``ylim`` the data ranges.
    """

    def __init__(self, img, rect, xlim, ylim, *, title="", xlabel="", ylabel="",
                 xticks=True, yticks=True, grid=True, font=0.45):
        self.img, self.rect = img, tuple(int(v) for v in rect)
        self.xlim, self.ylim = (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))
        if self.xlim[1] <= self.xlim[0]:
            self.xlim = (self.xlim[0], self.xlim[0] + 1.0)
        if self.ylim[1] <= self.ylim[0]:
            self.ylim = (self.ylim[0] - 0.5, self.ylim[0] + 0.5)
        self.font = font
        self._legend: list[tuple[str, tuple, str]] = []
        cv2 = _cv2()
        x0, y0, x1, y1 = self.rect
        self._ticks(xticks, yticks, grid)
        cv2.rectangle(img, (x0, y0), (x1, y1), BLACK, 1)
        if title:
            text(img, title, ((x0 + x1) / 2, y0 - 8), font * 1.25, BLACK, 1, "cb")
        if xlabel:
            text(img, xlabel, ((x0 + x1) / 2, y1 + 38), font * 1.1, BLACK, 1, "cb")
        if ylabel:
            vertical_text(img, ylabel, (x0 - 52, (y0 + y1) / 2), font * 1.1, BLACK, 1, "cm")

    def px(self, x, y):
        x0, y0, x1, y1 = self.rect
        X = x0 + (np.asarray(x, float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (x1 - x0)
        Y = y1 - (np.asarray(y, float) - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (y1 - y0)
        return X, Y

    def _ticks(self, xticks, yticks, grid):
        cv2 = _cv2()
        x0, y0, x1, y1 = self.rect
        if _want(xticks):
            xt = nice_ticks(*self.xlim, n=8) if xticks is True else np.asarray(xticks)
            step = float(np.median(np.diff(xt))) if len(xt) > 1 else 1.0
            for v in xt:
                X, _ = self.px(v, 0)
                X = int(round(float(X)))
                if grid:
                    cv2.line(self.img, (X, y0), (X, y1), LIGHT, 1)
                cv2.line(self.img, (X, y1), (X, y1 + 5), BLACK, 1)
                text(self.img, _fmt(v, step), (X, y1 + 8), self.font, BLACK, 1, "ct")
        if _want(yticks):
            yt = nice_ticks(*self.ylim, n=6) if yticks is True else np.asarray(yticks)
            step = float(np.median(np.diff(yt))) if len(yt) > 1 else 1.0
            for v in yt:
                _, Y = self.px(0, v)
                Y = int(round(float(Y)))
                if grid:
                    cv2.line(self.img, (x0, Y), (x1, Y), LIGHT, 1)
                cv2.line(self.img, (x0 - 5, Y), (x0, Y), BLACK, 1)
                text(self.img, _fmt(v, step), (x0 - 8, Y), self.font, BLACK, 1, "rm")

    def _clip_pts(self, x, y):
        X, Y = self.px(x, y)
        x0, y0, x1, y1 = self.rect
        ok = np.isfinite(X) & np.isfinite(Y)
        return np.column_stack([np.clip(X, x0, x1), np.clip(Y, y0, y1)]), ok

    def line(self, x, y, colour, thickness=2, dashed=False, label=None, dash_px=10):
        cv2 = _cv2()
        pts, ok = self._clip_pts(x, y)
        # split at non-finite values
        segs, cur = [], []
        for p, good in zip(pts, ok):
            if good:
                cur.append(p)
            elif cur:
                segs.append(np.array(cur)); cur = []
        if cur:
            segs.append(np.array(cur))
        for seg in segs:
            if dashed:
                self._dashed(seg, colour, thickness, dash_px)
            elif len(seg) > 1:
                cv2.polylines(self.img, [np.round(seg * 16).astype(np.int32)], False, colour,
                              thickness, cv2.LINE_AA, shift=4)
        if label:
            self._legend.append((label, colour, "dashed" if dashed else "solid"))

    def _dashed(self, seg, colour, thickness, dash_px):
        cv2 = _cv2()
        if len(seg) < 2:
            return
        d = np.r_[0, np.cumsum(np.linalg.norm(np.diff(seg, axis=0), axis=1))]
        if d[-1] <= 0:
            return
        s = np.arange(0, d[-1] + 1e-9, dash_px / 4.0)
        pts = np.column_stack([np.interp(s, d, seg[:, 0]), np.interp(s, d, seg[:, 1])])
        on = (s // dash_px) % 2 == 0
        for i in range(len(pts) - 1):
            if on[i]:
                cv2.line(self.img, tuple(np.round(pts[i] * 16).astype(int)),
                         tuple(np.round(pts[i + 1] * 16).astype(int)), colour, thickness,
                         cv2.LINE_AA, shift=4)

    def vspan(self, xa, xb, colour, label=None):
        cv2 = _cv2()
        x0, y0, x1, y1 = self.rect
        Xa, _ = self.px(xa, 0)
        Xb, _ = self.px(xb, 0)
        Xa, Xb = int(np.clip(Xa, x0, x1)), int(np.clip(Xb, x0, x1))
        if Xb > Xa:
            cv2.rectangle(self.img, (Xa, y0 + 1), (Xb, y1 - 1), colour, -1)
        if label:
            text(self.img, label, ((Xa + Xb) / 2, y0 + 6), self.font * 0.85, GREY, 1, "ct")

    def hline(self, y, colour=GREY, thickness=1):
        self.line([self.xlim[0], self.xlim[1]], [y, y], colour, thickness)

    def bars(self, x, heights, width, colour, label=None):
        cv2 = _cv2()
        for xi, h in zip(x, heights):
            Xa, Ya = self.px(xi - width / 2, 0)
            Xb, Yb = self.px(xi + width / 2, h)
            x0, y0, x1, y1 = self.rect
            pa = (int(np.clip(Xa, x0, x1)), int(np.clip(Ya, y0, y1)))
            pb = (int(np.clip(Xb, x0, x1)), int(np.clip(Yb, y0, y1)))
            cv2.rectangle(self.img, pa, pb, colour, -1)
        if label:
            self._legend.append((label, colour, "box"))

    def legend(self, where="tr", columns=1):
        cv2 = _cv2()
        if not self._legend:
            return
        x0, y0, x1, y1 = self.rect
        sizes = [cv2.getTextSize(l, cv2.FONT_HERSHEY_SIMPLEX, self.font, 1)[0]
                 for l, _, _ in self._legend]
        rows = math.ceil(len(self._legend) / columns)
        colw = max(w for w, _ in sizes) + 46
        rowh = max(h for _, h in sizes) + 10
        W, H = colw * columns + 10, rowh * rows + 10
        if where == "outside":           # to the right of the axes, top-aligned
            lx, ly = x1 + 12, y0
        else:
            lx = x1 - W - 8 if where[1] == "r" else x0 + 8
            ly = y0 + 8 if where[0] == "t" else y1 - H - 8
        cv2.rectangle(self.img, (lx, ly), (lx + W, ly + H), WHITE, -1)
        cv2.rectangle(self.img, (lx, ly), (lx + W, ly + H), GREY, 1)
        for i, (label, colour, style) in enumerate(self._legend):
            c, r = divmod(i, rows)
            cx, cy = lx + 8 + c * colw, ly + 5 + r * rowh + rowh // 2
            if style == "box":
                cv2.rectangle(self.img, (cx, cy - 5), (cx + 28, cy + 5), colour, -1)
            elif style == "dashed":
                for k in range(0, 28, 10):
                    cv2.line(self.img, (cx + k, cy), (cx + min(k + 5, 28), cy), colour, 2, cv2.LINE_AA)
            else:
                cv2.line(self.img, (cx, cy), (cx + 28, cy), colour, 2, cv2.LINE_AA)
            text(self.img, label, (cx + 36, cy), self.font, BLACK, 1, "lm")


def canvas(width, height):
    return np.full((height, width, 3), 255, np.uint8)


def colormap(values: np.ndarray, vmin: float, vmax: float, diverging=False) -> np.ndarray:
    """BGR colours: viridis for magnitudes, blue-white-red for signed differences."""
    cv2 = _cv2()
    v = np.asarray(values, float)
    if diverging:
        m = max(abs(vmin), abs(vmax), 1e-12)
        u = np.clip(v / m, -1, 1)
        r = np.where(u > 0, 1.0, 1.0 + u)
        b = np.where(u < 0, 1.0, 1.0 - u)
        g = 1.0 - np.abs(u)
        return (np.stack([b, g, r], -1) * 255).astype(np.uint8)
    u = np.clip((v - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)
    return lut[(u * 255).astype(int), 0]


def heatmap(img, rect, Z, vmin, vmax, diverging=False):
    """Fill ``rect`` with matrix Z (rows top→bottom) via nearest-neighbour scaling."""
    cv2 = _cv2()
    x0, y0, x1, y1 = rect
    col = colormap(Z, vmin, vmax, diverging)
    img[y0:y1, x0:x1] = cv2.resize(col, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)


def colorbar(img, rect, vmin, vmax, label, diverging=False, font=0.42):
    x0, y0, x1, y1 = rect
    vals = np.linspace(vmax, vmin, y1 - y0)[:, None].repeat(x1 - x0, 1)
    if diverging:
        m = max(abs(vmin), abs(vmax))
        vals = np.linspace(m, -m, y1 - y0)[:, None].repeat(x1 - x0, 1)
        vmin, vmax = -m, m
    img[y0:y1, x0:x1] = colormap(vals, vmin, vmax, diverging)
    _cv2().rectangle(img, (x0, y0), (x1, y1), BLACK, 1)
    ticks = nice_ticks(vmin, vmax, 5)
    step = float(np.median(np.diff(ticks))) if len(ticks) > 1 else 1
    for v in ticks:
        Y = y1 - (v - vmin) / max(vmax - vmin, 1e-12) * (y1 - y0)
        text(img, _fmt(v, step), (x1 + 5, Y), font, BLACK, 1, "lm")
    text(img, label, ((x0 + x1) / 2, y0 - 6), font, BLACK, 1, "cb")


# --- figures -----------------------------------------------------------------------------------
def groups_figure(actuations, timestamps, events: list[Event], labels: list[str] | None = None,
                  title: str = "Group actuations (Figures 6-6, 6-7)") -> np.ndarray:
    """Figures 6-6/6-7: the 7 group actuations over time, phases shaded, exponential phase fits."""
    a = np.asarray(actuations, float)
    t = np.asarray(timestamps, float)
    g = a @ group_matrix().T                       # (T, 7)
    img = canvas(1400, 640)
    lo, hi = float(min(g.min(), 0.0)), float(g.max())
    pad = 0.08 * (hi - lo if hi > lo else 1.0)
    rect = (90, 60, 1130, 560)
    xt = nice_ticks(t[0], t[-1], 12)
    p = Plot(img, rect, (t[0], t[-1]), (lo - pad, hi + pad), title=title,
             xlabel="time (s)", ylabel="group actuation (mean of members)", grid=False, xticks=xt)
    for k, ev in enumerate(events):
        for name, (i0, i1) in ev.phase_ranges().items():
            p.vspan(t[i0], t[i1], PHASE_COLOURS[name], label=name)
        lab = labels[k] if labels else f"event {k + 1}"
        X, _ = p.px(t[ev.peak], 0)
        text(img, f"{lab} #{k + 1}", (float(X), rect[3] - 10), 0.5, BLACK, 1, "cb")
    p2 = Plot(img, p.rect, p.xlim, p.ylim, grid=True, xticks=xt)   # grid over the spans
    for ev in events:   # the end of the hold: where the release fit starts
        p2.line([t[ev.hold_end]] * 2, [p.ylim[0], p.ylim[1]], GREY, 1, dashed=True, dash_px=4)
    p2.hline(0.0, GREY)
    peak = np.abs(g).max(axis=0)
    for j in range(g.shape[1]):
        p2.line(t, g[:, j], PALETTE[j], 2, label=f"{j + 1}: {GROUP_NAMES[j + 1]}")
    fitted = False
    for ev in events:
        for j in range(g.shape[1]):
            if peak[j] < 0.2 * peak.max():
                continue           # fits of inactive groups are noise
            fits = fit_phases(a, t, ev, signal=g[:, j])
            for name in ("application", "release"):
                f = fits[name]
                if f.method == "none" or f.n < 2:
                    continue
                tt = np.linspace(f.t0, f.t1, 40)
                p2.line(tt, f.evaluate(tt), BLACK, 1, dashed=True, dash_px=6,
                        label=None if fitted else "exponential fit")
                fitted = True
    p2.legend("outside")
    text(img, "shaded: application / release / relaxation of each detected event; grey dashes: "
         "end of the hold (start of the release fit)", (90, 620), 0.45, GREY, 1, "lb")
    return img


def features_figure(db: dict, clip_features: list[tuple[str, np.ndarray]] | None = None,
                    title: str = "Feature vectors: peak muscle actuations per class (Figure 7-5)"
                    ) -> np.ndarray:
    """Figure 7-5: the class mean feature vectors (first 36 entries) as bars per class."""
    classes = list(db["classes"])
    n = len(classes)
    ph = 140
    top, left = 60, 90
    img = canvas(1200, top + n * (ph + 18) + 190)
    means = np.array([db["means"][c][:N_ACTUATORS] for c in classes])
    vmax = max(float(np.abs(means).max()), 1e-6)
    if clip_features:
        vmax = max(vmax, max(float(np.abs(f[:N_ACTUATORS]).max()) for _, f in clip_features))
    x = np.arange(N_ACTUATORS)
    text(img, title, (600, 30), 0.6, BLACK, 1, "cb")
    p = None
    for i, c in enumerate(classes):
        y0 = top + i * (ph + 18)
        p = Plot(img, (left, y0, 1170, y0 + ph), (-0.6, N_ACTUATORS - 0.4),
                 (min(0.0, -0.15 * vmax), 1.7 * vmax), xticks=[], yticks=nice_ticks(0, vmax, 3),
                 ylabel="")
        p.bars(x, means[i], 0.7, PALETTE[i % len(PALETTE)], label=f"{c} (class mean)")
        p.hline(0.0, BLACK)
        for k, (lab, f) in enumerate(clip_features or []):
            if lab == c:
                p.line(x, f[:N_ACTUATORS], BLACK, 2, dashed=True, label=f"this clip, event {k + 1}")
        p.legend("tr")
    # muscle names under the last panel, vertical
    yb = p.rect[3]
    for j in x:
        X, _ = p.px(j, 0)
        vertical_text(img, ACTUATOR_IDS[j], (float(X), yb + 6), 0.4, BLACK, 1, "ct")
    return img


def _bands(vertices: np.ndarray, n_bands: int = 36):
    """Assign each vertex to a horizontal band of the face (top band = forehead)."""
    y = vertices[:, 1]
    edges = np.linspace(y.max() + 1e-6, y.min() - 1e-6, n_bands + 1)
    band = np.clip(np.searchsorted(-edges, -y, side="right") - 1, 0, n_bands - 1)
    return band, edges


def _band_means(mag: np.ndarray, band: np.ndarray, n_bands: int) -> np.ndarray:
    """(T, n) per-vertex magnitudes → (n_bands, T) band means."""
    S = np.zeros((n_bands, mag.shape[1]))
    S[band, np.arange(mag.shape[1])] = 1.0
    cnt = np.maximum(S.sum(axis=1, keepdims=True), 1)
    return (S / cnt) @ mag.T


def facs_ramp(event: Event, T: int, intensity: float) -> np.ndarray:
    """(T,) FACS-style linear actuation profile: 0 → intensity over application, held, linear down
    over the release (the linear ramps of §6.1 "current systems")."""
    r = np.zeros(T)
    i = np.arange(T)
    up = (i >= event.start) & (i <= event.apply_end)
    r[up] = (i[up] - event.start) / max(event.apply_end - event.start, 1)
    r[(i > event.apply_end) & (i <= event.hold_end)] = 1.0
    dn = (i > event.hold_end) & (i <= event.end)
    r[dn] = 1.0 - (i[dn] - event.hold_end) / max(event.end - event.hold_end, 1)
    return r * intensity


def deformation_figure(displacements, timestamps, event: Event, label: str, U, vertices,
                       actuations) -> np.ndarray:
    """Figures 6-2..6-5: FACS linear ramp of ``U e`` versus the observed deformation (event window).

    ``displacements`` (T, n, 3) mm observed; ``U`` (3n, 36) static responses; ``vertices`` (n, 3)
    rest positions (for the face-height axis and the spatial panels).  The ramp's intensity is the
    least-squares fit of the observed peak actuations onto the library expression ``e``.
    """
    d = np.asarray(displacements, float)
    t = np.asarray(timestamps, float)
    T, n = d.shape[:2]
    e = expression_actuations(label)
    a_pk = np.asarray(actuations)[event.peak]
    intensity = max(float(a_pk @ e / (e @ e)), 0.05)
    ramp = facs_ramp(event, T, intensity)
    Ue = (np.asarray(U, float) @ e).reshape(n, 3)
    facs = ramp[:, None, None] * Ue[None]
    i0 = max(event.start - 5, 0)
    i1 = min(event.relax_end, T - 1)
    win = slice(i0, i1 + 1)
    mag_obs = np.linalg.norm(d[win], axis=2)
    mag_facs = np.linalg.norm(facs[win], axis=2)
    nb = 36
    band, edges = _bands(np.asarray(vertices, float), nb)
    B_obs = _band_means(mag_obs, band, nb)
    B_facs = _band_means(mag_facs, band, nb)
    vmax = max(float(B_obs.max()), float(B_facs.max()), 1e-6)
    img = canvas(1500, 980)
    title = (f"{label}: FACS linear ramp of the library expression vs observed deformation "
             f"(Figures 6-2 to 6-5)")
    text(img, title, (750, 32), 0.65, BLACK, 1, "cb")
    tw = t[win]
    panels = [("FACS-style linear ramp  (U e, intensity %.2f)" % intensity, B_facs, False),
              ("observed (FACS+)", B_obs, False), ("observed - FACS", B_obs - B_facs, True)]
    W0, gap, pw, top, ph = 110, 90, 370, 90, 380
    for k, (name, B, div) in enumerate(panels):
        x0 = W0 + k * (pw + gap)
        rect = (x0, top, x0 + pw, top + ph)
        if div:
            m = max(float(np.abs(B).max()), 1e-6)
            heatmap(img, rect, B, -m, m, diverging=True)
        else:
            heatmap(img, rect, B, 0.0, vmax)
        Plot(img, rect, (tw[0], tw[-1]), (edges[-1], edges[0]), title=name, xlabel="time (s)",
             ylabel="face height y (mm): chin ... forehead" if k == 0 else "", grid=False)
        cb = (rect[2] + 8, top + 20, rect[2] + 22, top + ph - 20)
        if div:
            colorbar(img, cb, -m, m, "mm", diverging=True)
        elif k == 1:
            colorbar(img, cb, 0.0, vmax, "mm")
    # spatial pattern at the peak frame, projected on the face (x right = subject's left)
    V = np.asarray(vertices, float)
    sp_top, sp_h = 560, 380
    pk = event.peak
    mags = [np.linalg.norm(facs[pk], axis=1), np.linalg.norm(d[pk], axis=1)]
    mags.append(mags[1] - mags[0])
    vm = max(float(mags[0].max()), float(mags[1].max()), 1e-6)
    names = ["FACS at the peak", f"observed at the peak (t = {t[pk]:.2f} s)", "observed - FACS"]
    cv2 = _cv2()
    for k in range(3):
        x0 = W0 + k * (pw + gap)
        rect = (x0, sp_top, x0 + pw, sp_top + sp_h)
        span = np.ptp(V[:, :2], axis=0)
        s = min((pw - 20) / span[0], (sp_h - 20) / span[1])
        cx, cy = (rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2
        P = np.column_stack([cx + (V[:, 0] - V[:, 0].mean()) * s,
                             cy - (V[:, 1] - V[:, 1].mean()) * s])
        div = k == 2
        m = max(float(np.abs(mags[2]).max()), 1e-6) if div else vm
        cols = colormap(mags[k], -m if div else 0.0, m, div)
        order = np.argsort(np.abs(mags[k]))
        for v in order:
            cv2.circle(img, (int(P[v, 0]), int(P[v, 1])), 3, tuple(int(c) for c in cols[v]), -1,
                       cv2.LINE_AA)
        cv2.rectangle(img, rect[:2], rect[2:], GREY, 1)
        text(img, names[k], (cx, sp_top - 8), 0.5, BLACK, 1, "cb")
        if k == 0:
            text(img, "|displacement| per vertex, frontal view (subject's left on the right)",
                 (rect[0], rect[3] + 22), 0.45, GREY, 1, "lb")
        if k >= 1:
            colorbar(img, (rect[2] + 8, sp_top + 20, rect[2] + 22, sp_top + sp_h - 20),
                     -m if div else 0.0, m, "mm", diverging=div)
    return img


# --- command -----------------------------------------------------------------------------------
def _physics_U(model_hash):
    try:
        from .facemodel import generic_face
        from .physics import face_physics
        m = generic_face()
        if not model_hash or m.hash() != model_hash:   # only the result's own face model
            return None, None
        return np.asarray(face_physics(m).U), np.asarray(m.vertices)
    except Exception:
        return None, None


def write_png(path, img, params=()) -> None:
    """Write a PNG atomically (temporary name + rename); ``params`` as ``cv2.imencode``'s, e.g.
    ``[cv2.IMWRITE_PNG_COMPRESSION, 9]``."""
    from .cache import atomic_open

    cv2 = _cv2()
    ok, buf = cv2.imencode(".png", img, list(params))
    if not ok:
        raise OSError(f"cannot encode {path}")
    with atomic_open(path) as f:
        f.write(buf.tobytes())


def report(result, out_dir, *, U=None, vertices=None, db=None,
           notes: list[str] | None = None) -> list[Path]:
    """Write the report figures for ``result`` (path, ``ConversionResult`` or series) into
    ``out_dir``; returns the files written (``notes`` collects why a figure was skipped)."""
    from .recognition import as_series, event_feature, load_db, rank, validate_db
    from .analysis import FeatureOptions

    s = as_series(result)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    db = load_db() if db is None else (validate_db(db) if isinstance(db, dict) else load_db(db))
    opts = FeatureOptions.from_dict(db.get("feature", {}))
    events = detect_events(s.actuations, s.timestamps)
    labels, feats = [], []
    for ev in events:
        f = event_feature(s.actuations, s.timestamps, ev, opts)
        labels.append(rank(f, db)[0][0])
        feats.append((labels[-1], f))
    written = []
    p = out / "groups.png"
    write_png(p, groups_figure(s.actuations, s.timestamps, events, labels))
    written.append(p)
    p = out / "features.png"
    write_png(p, features_figure(db, feats))
    written.append(p)
    if vertices is None:
        vertices = s.metadata.get("_vertices")
    if (U is None or vertices is None) and s.displacements is not None:
        U2, V2 = _physics_U(s.model_hash)
        U = U if U is not None else U2
        vertices = vertices if vertices is not None else V2
    if vertices is None and s.path:
        with np.load(s.path) as z:
            if "placement_vertices" in z.files:
                vertices = z["placement_vertices"]
    if U is not None and s.displacements is not None and \
            np.asarray(U).shape[0] != 3 * np.asarray(s.displacements).shape[1]:
        if notes is not None:
            notes.append(f"U has {np.asarray(U).shape[0]} rows but the result's mesh has "
                         f"{np.asarray(s.displacements).shape[1]} vertices")
        U = None
    if s.displacements is not None and U is not None and vertices is not None:
        for k, (ev, lab) in enumerate(zip(events, labels), start=1):
            p = out / f"deformation_{lab}_{k}.png"
            write_png(p, deformation_figure(s.displacements, s.timestamps, ev, lab, U, vertices,
                                            s.actuations))
            written.append(p)
    if notes is not None and not any(f.name.startswith("deformation_") for f in written):
        notes.append("no deformation figures (" + (
            "no expression event found" if not events else
            "no displacements in the result" if s.displacements is None else
            "the physics (static responses U) of the result's face model is unavailable") + ")")
    # An earlier report into this folder may have had other events: its figures would read as
    # this result's.  Only files of the report's own names go.
    for stale in out.glob("deformation_*_*.png"):
        if stale not in written:
            stale.unlink()
    return written


def report_command(result, out_dir, *, U=None, vertices=None, db=None, stdout=None,
                   stderr=None) -> int:
    """``facsplus report RESULT.npz -o DIR``: exit code 0, or one line on stderr and 1/3/5."""
    from .recognition import DatabaseError, ResultError
    from .analysis import AnalysisError

    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    created = not Path(out_dir).exists()
    try:
        notes: list[str] = []
        try:
            files = report(result, out_dir, U=U, vertices=vertices, db=db, notes=notes)
        except BaseException:
            if created:             # a failed report leaves no folder it made (nor part of one)
                shutil.rmtree(out_dir, ignore_errors=True)
            raise
    except (ResultError, DatabaseError) as exc:
        print(f"facsplus report: {exc}", file=stderr)
        return getattr(exc, "exit_code", 3) if isinstance(exc, DatabaseError) else 3
    except AnalysisError as exc:
        print(f"facsplus report: {exc}", file=stderr)
        return 1
    except OSError as exc:
        print(f"facsplus report: cannot write to {out_dir}: {exc.strerror or exc}", file=stderr)
        return 5
    for note in notes:
        print(f"facsplus report: note: {note}", file=stderr)
    for f in files:
        print(str(f), file=stdout)
    return 0
