"""Image → mesh mapping 𝓜 (thesis §5.3, Eq. 5.1–5.3; Λm = 𝓜 Λv of §5.4).

The fitted mesh is projected into the placement frame (orthographic, ``Placement.project``) and
rasterised once per placement with a z-buffer (nearer triangles hide the ones behind, back-facing
triangles are dropped): every face pixel gets its triangle and barycentric coordinates.  Pixels
outside the projected face are ignored (the face mask of Figure 5-5).  Two levels, as the thesis's
multi-grid:

* **coarse** — each region's window is the set of pixels inside its projected triangles
  (Figure 5-6); the flow is averaged over it, weighted by the flow's inverse covariance, and applied to
  the region's centroid node; the 80 region motions are spread smoothly over the vertices.
* **fine** — the remaining (higher-frequency) motion is applied to the vertices through the weighting
  functions 𝓕 inside each triangle: the barycentric weights of the pixels, combined with their 2×2
  inverse covariance, accumulated onto the triangle's vertices (the way a distributed load becomes
  nodal loads).  The coarse value acts as a prior, so a vertex with little texture falls back to its
  region's motion instead of to noise.

Everything per frame is a sparse mat-vec with matrices built here (``B`` pixel→vertex, ``R``
pixel→region).  The vertex measurement's covariance is the inverse of the accumulated information,
inflated by the flow's correlation area (neighbouring flow vectors are not independent).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .actuators import REGION_NAMES


class MappingError(ValueError):
    """The face does not project into the image (bad placement) or inputs have wrong shapes."""


@dataclass
class ImageMapping:
    """𝓜 for one placement.

    Attributes
    ----------
    pixels : (p, 2) int — (x, y) of the face pixels in the placement frame.
    B : csr (p, n) — barycentric weights of each pixel on its triangle's three vertices (𝓕).
    R : csr (80, p) — region window membership (pixel in a triangle of the region).
    coarse_weights : (n, 80) — smooth spread of region motions onto the vertices (rows sum to 1).
    vertex_px : (n, 2) — projected vertex positions (px) in the placement frame.
    support : (n,) — Σ barycentric weight of each vertex (pixel-equivalents that see it).
    box : (x0, y0, x1, y1) — the face's bounding box in the placement frame (not padded).
    """

    pixels: np.ndarray
    B: sp.csr_matrix
    R: sp.csr_matrix
    coarse_weights: np.ndarray
    vertex_px: np.ndarray
    support: np.ndarray
    region_pixels: np.ndarray
    box: tuple[int, int, int, int]
    image_size: tuple[int, int]
    correlation_area: float = 16.0
    prior_pixels: float = 0.5
    sweeps: int = 3

    @property
    def n_vertices(self) -> int:
        return self.B.shape[1]

    def mask(self) -> np.ndarray:
        """(H, W) bool face mask of the placement frame (Figure 5-5)."""
        w, h = self.image_size
        m = np.zeros((h, w), bool)
        m[self.pixels[:, 1], self.pixels[:, 0]] = True
        return m

    def padded_box(self, pad: float = 0.15, pose=None) -> tuple[int, int, int, int]:
        """The face box grown by ``pad`` of its size (and moved by ``pose``), clipped to the image."""
        x0, y0, x1, y1 = self.box
        px, py = pad * (x1 - x0), pad * (y1 - y0)
        corners = np.array([[x0 - px, y0 - py], [x1 + px, y0 - py], [x0 - px, y1 + py], [x1 + px, y1 + py]])
        if pose is not None:
            corners = pose.apply(corners)
        w, h = self.image_size
        lo = np.floor(corners.min(0)).astype(int)
        hi = np.ceil(corners.max(0)).astype(int) + 1
        return (int(np.clip(lo[0], 0, w - 1)), int(np.clip(lo[1], 0, h - 1)),
                int(np.clip(hi[0], 1, w)), int(np.clip(hi[1], 1, h)))

    def interpolate(self, vertex_values: np.ndarray) -> np.ndarray:
        """(n, c) vertex values → (p, c) at the face pixels (the same barycentric 𝓕)."""
        return self.B @ vertex_values

    def subsampled(self, step: int, origin: tuple[int, int] = (0, 0)) -> "ImageMapping":
        """𝓜 on every ``step``-th face pixel in x and y (the grid through ``origin``).

        Flow vectors closer than the correlation length carry the same information (the flow's
        window is far wider than a pixel), so a sparser grid measures the same motion at a
        ``step²`` fraction of the cost.  Each sample stands for ``step²`` pixels: the correlation
        area and the coarse prior's pixel worth are divided by ``step²``, so the vertex information
        Λm⁻¹ keeps its meaning (per unit image area, not per sample).  ``support`` stays the
        full-resolution pixel-equivalents (which vertices the camera sees does not depend on
        how densely 𝓜 samples them).
        """
        step = int(step)
        if step <= 1:
            return self
        ox, oy = int(origin[0]), int(origin[1])
        sel = np.flatnonzero(((self.pixels[:, 0] - ox) % step == 0) & ((self.pixels[:, 1] - oy) % step == 0))
        B = self.B[sel]
        R = self.R[:, sel].tocsr()
        region_pixels = np.asarray(R.sum(1)).ravel()
        s2 = float(step * step)
        return ImageMapping(pixels=self.pixels[sel], B=B, R=R, coarse_weights=self.coarse_weights,
                            vertex_px=self.vertex_px, support=self.support,
                            region_pixels=region_pixels, box=self.box, image_size=self.image_size,
                            correlation_area=self.correlation_area / s2,
                            prior_pixels=self.prior_pixels / s2, sweeps=self.sweeps)


def rasterize(vertex_px: np.ndarray, triangles: np.ndarray, depth: np.ndarray, image_size,
              front: np.ndarray | None = None):
    """Z-buffered rasterisation of projected triangles at pixel centres.

    Returns ``(pixels (p,2) int, tri (p,) int, bary (p,3))`` — each covered pixel once, the nearest
    (largest ``depth``) front-facing triangle winning.
    """
    w, h = image_size
    tri = np.asarray(triangles, dtype=np.int64)
    if front is not None:
        tri_ids = np.flatnonzero(front)
    else:
        tri_ids = np.arange(len(tri))
    P = vertex_px[tri[tri_ids]]                              # (t, 3, 2)
    lo = np.floor(P.min(1)).astype(np.int64)
    hi = np.ceil(P.max(1)).astype(np.int64)
    lo = np.clip(lo, 0, [w - 1, h - 1])
    hi = np.clip(hi, 0, [w - 1, h - 1])
    bw, bh = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    cnt = bw * bh
    ok = (cnt > 0) & (hi[:, 0] >= lo[:, 0]) & (hi[:, 1] >= lo[:, 1])
    tri_ids, P, lo, bw, cnt = tri_ids[ok], P[ok], lo[ok], bw[ok], cnt[ok]
    t_rep = np.repeat(np.arange(len(tri_ids)), cnt)
    start = np.repeat(np.cumsum(cnt) - cnt, cnt)
    local = np.arange(len(t_rep)) - start
    px = lo[t_rep, 0] + local % bw[t_rep]
    py = lo[t_rep, 1] + local // bw[t_rep]
    a, b, c = P[t_rep, 0], P[t_rep, 1], P[t_rep, 2]
    v0, v1 = b - a, c - a
    d = np.stack([px, py], 1) - a
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    den = np.where(np.abs(den) < 1e-12, np.nan, den)
    l1 = (d[:, 0] * v1[:, 1] - d[:, 1] * v1[:, 0]) / den
    l2 = (v0[:, 0] * d[:, 1] - v0[:, 1] * d[:, 0]) / den
    l0 = 1.0 - l1 - l2
    eps = -1e-9
    inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    t_rep, px, py = t_rep[inside], px[inside], py[inside]
    bary = np.stack([l0[inside], l1[inside], l2[inside]], 1)
    tg = tri_ids[t_rep]
    z = (depth[tri[tg]] * bary).sum(1)
    pid = py * w + px
    order = np.lexsort((z, pid))                             # by pixel, then depth ascending
    pid_sorted = pid[order]
    last = np.ones(len(order), bool)
    last[:-1] = pid_sorted[1:] != pid_sorted[:-1]            # nearest = last of each pixel's run
    sel = order[last]
    return np.stack([px[sel], py[sel]], 1), tg[sel], np.clip(bary[sel], 0.0, 1.0)


def build_mapping(model, placement, *, correlation_area: float = 16.0,
                  prior_pixels: float = 0.5) -> ImageMapping:
    """𝓜 for the fitted mesh of ``placement`` (orthographic, placement frame).

    ``model`` gives the topology and regions (``triangles``, ``triangle_region``); the geometry is the
    *fitted* ``placement.vertices``.
    """
    V = np.asarray(placement.vertices, dtype=np.float64)
    tri = np.asarray(model.triangles, dtype=np.int64)
    w, h = (int(placement.image_size[0]), int(placement.image_size[1]))
    vpx = np.asarray(placement.project(V), dtype=np.float64)
    if not np.isfinite(vpx).all():
        raise MappingError("the placement projects vertices to non-finite pixels")
    e1 = V[tri[:, 1], :2] - V[tri[:, 0], :2]
    e2 = V[tri[:, 2], :2] - V[tri[:, 0], :2]
    front = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 1e-9   # normal toward the camera (+z)
    pixels, tri_of, bary = rasterize(vpx, tri, V[:, 2], (w, h), front)
    if len(pixels) < 100:
        raise MappingError(f"the face covers only {len(pixels)} pixels of the {w}x{h} image")
    n = len(V)
    p = len(pixels)
    rows = np.repeat(np.arange(p), 3)
    B = sp.csr_matrix((bary.ravel(), (rows, tri[tri_of].ravel())), shape=(p, n))
    reg = np.asarray(model.triangle_region, dtype=np.int64)[tri_of]
    nreg = len(REGION_NAMES)
    R = sp.csr_matrix((np.ones(p), (reg, np.arange(p))), shape=(nreg, p))
    region_pixels = np.asarray(R.sum(1)).ravel()
    # Region centroid nodes in the image: the window's pixel centroid (or the region's vertices').
    cen = np.zeros((nreg, 2))
    has = region_pixels > 0
    cen[has] = (R @ pixels.astype(np.float64))[has] / region_pixels[has, None]
    vreg = np.asarray(model.vertex_region, dtype=np.int64)
    for r in np.flatnonzero(~has):
        sel = vreg == r
        cen[r] = vpx[sel].mean(0) if sel.any() else vpx.mean(0)
    # Smooth spread of region motions onto vertices: Gaussian in the image with the typical
    # region radius, so the coarse field has no steps at region borders.
    radius = np.sqrt(np.median(region_pixels[has]) / np.pi)
    d2 = ((vpx[:, None, :] - cen[None, :, :]) ** 2).sum(-1)
    cw = np.exp(-0.5 * d2 / radius ** 2) * has[None, :]
    cw /= np.maximum(cw.sum(1, keepdims=True), 1e-300)
    support = np.asarray(B.sum(0)).ravel()
    box = (int(pixels[:, 0].min()), int(pixels[:, 1].min()), int(pixels[:, 0].max()) + 1,
           int(pixels[:, 1].max()) + 1)
    return ImageMapping(pixels=pixels, B=B, R=R, coarse_weights=cw, vertex_px=vpx, support=support,
                        region_pixels=region_pixels, box=box, image_size=(w, h),
                        correlation_area=float(correlation_area), prior_pixels=float(prior_pixels))


def information(cov: np.ndarray) -> np.ndarray:
    """(…, 3) covariances (var_u, cov_uv, var_v) → information (a, b, c) of ``[[a, b], [b, c]]``."""
    vu, cuv, vv = cov[..., 0].astype(np.float64), cov[..., 1].astype(np.float64), cov[..., 2].astype(np.float64)
    det = np.maximum(vu * vv - cuv * cuv, 1e-12)
    return np.stack([vv / det, -cuv / det, vu / det], -1)


def _solve2(W: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Per-row 2×2 solve ``[[a, b], [b, c]] x = r``."""
    a, b, c = W[:, 0], W[:, 1], W[:, 2]
    det = a * c - b * b
    det = np.where(np.abs(det) < 1e-300, np.inf, det)
    return np.stack([(c * r[:, 0] - b * r[:, 1]) / det, (a * r[:, 1] - b * r[:, 0]) / det], 1)


@dataclass
class MappedMotion:
    """Output of 𝓜 for one frame (placement-frame pixels)."""

    vertex_flow: np.ndarray      # (n, 2) px: v_g = 𝓕(coarse + fine)   (Eq. 5.3)
    vertex_info: np.ndarray      # (n, 3) Λm⁻¹ per vertex (a, b, c), px⁻²   (Λm = 𝓜 Λv)
    region_flow: np.ndarray      # (80, 2) px: coarse level, applied to the region centroids
    region_info: np.ndarray      # (80, 3)


def map_motion(m: ImageMapping, flow_px: np.ndarray, cov_px: np.ndarray) -> MappedMotion:
    """Apply 𝓜 to the flow sampled at the face pixels (``flow_px`` (p,2), ``cov_px`` (p,3)).

    Coarse: inverse-covariance weighted mean per region window → region centroid, spread smoothly
    to the vertices.  Fine: the residual's barycentric/inverse-covariance weighted mean per vertex,
    with the coarse value as a prior worth ``prior_pixels`` pixels of its region.  The vertex
    information is divided by the correlation area (flow vectors closer than that are not
    independent measurements).
    """
    p = len(m.pixels)
    if flow_px.shape != (p, 2) or cov_px.shape != (p, 3):
        raise MappingError(f"flow/cov at the face pixels must be ({p},2)/({p},3), got "
                           f"{flow_px.shape}/{cov_px.shape}")
    Wp = information(cov_px)
    Wp[~np.isfinite(Wp).all(1)] = 0.0
    g = np.where(np.isfinite(flow_px), flow_px, 0.0).astype(np.float64)
    Wg = np.stack([Wp[:, 0] * g[:, 0] + Wp[:, 1] * g[:, 1], Wp[:, 1] * g[:, 0] + Wp[:, 2] * g[:, 1]], 1)
    # Coarse level (region windows, Figure 5-6).
    # (Separate products instead of one on a stacked (p, 6) copy: the copy cost more than the
    # second pass over the sparse matrix.)
    region_info = m.R @ Wp
    region_flow = _solve2(region_info, m.R @ Wg)
    tr = region_info[:, 0] + region_info[:, 2]
    # Spread weighted by each region's information: (C diag(tr)) f / (C tr), without the n×80 product.
    coarse_v = (m.coarse_weights @ (tr[:, None] * region_flow)) / np.maximum(m.coarse_weights @ tr, 1e-300)[:, None]
    # Fine level: residual through 𝓕 (barycentric weights ⊗ inverse covariance).
    resid = g - m.B @ coarse_v
    Wr = np.stack([Wp[:, 0] * resid[:, 0] + Wp[:, 1] * resid[:, 1],
                   Wp[:, 1] * resid[:, 0] + Wp[:, 2] * resid[:, 1]], 1)
    BT = m.B.T
    # Prior from the coarse level: the region's mean information per pixel × prior_pixels.
    per_pix = region_info / np.maximum(m.region_pixels, 1.0)[:, None]
    W0 = m.prior_pixels * (m.coarse_weights @ per_pix)
    Wv = BT @ Wp + W0
    fine = _solve2(Wv, BT @ Wr)
    # The lumped (row-sum) weights smooth the field (a hat-function average); a few Richardson
    # sweeps on the consistent least-squares problem (BᵀWB + W0) d = BᵀW r, preconditioned by the
    # lumped matrix, remove that bias, so a piecewise-linear field is reproduced at the vertices.
    for _ in range(m.sweeps):
        rr = resid - m.B @ fine
        Wr = np.stack([Wp[:, 0] * rr[:, 0] + Wp[:, 1] * rr[:, 1],
                       Wp[:, 1] * rr[:, 0] + Wp[:, 2] * rr[:, 1]], 1)
        g0 = np.stack([W0[:, 0] * fine[:, 0] + W0[:, 1] * fine[:, 1],
                       W0[:, 1] * fine[:, 0] + W0[:, 2] * fine[:, 1]], 1)
        fine = fine + _solve2(Wv, BT @ Wr - g0)
    vertex_flow = coarse_v + fine
    return MappedMotion(vertex_flow=vertex_flow, vertex_info=Wv / m.correlation_area,
                        region_flow=region_flow, region_info=region_info / m.correlation_area)
