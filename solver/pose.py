"""Rigid head motion: a robust 2-D similarity per frame from the fixed nodes (thesis §8.4).

The thesis (§8.4) names rigid head motion as its main limitation: with an orthographic camera, a head
that translates, rolls or moves toward the camera produces flow that the deformable model would
wrongly explain with muscles.  FACS+ estimates, per frame, the image similarity of the *fixed* nodes
(eye–nose bridge and the upper outer edge, which no muscle moves) and removes it before the
non-rigid estimate.

Conventions (team brief, "Pose, projection and what Blender shows"): image x right, y down;
``R_img(θ) = [[cos θ, sin θ], [−sin θ, cos θ]]`` is a rotation that *looks* counter-clockwise; the
pose maps placement-frame pixels to frame pixels about the fixed nodes' centroid ``c``::

    p_frame = c + (tx, ty) + scale · R_img(roll) · (p_placement − c)

The model is linear in ``(tx, ty, α, β)`` with ``α = s cos θ`` and ``β = s sin θ``:
``p_frame − c = t + [[α, β], [−β, α]] (p − c)``; a weighted least-squares step with each point's 2×2
information matrix (the inverse flow covariance) is exact, and iteratively re-weighted least squares
with Huber weights on the Mahalanobis residual makes it robust (a 2-point RANSAC seeds it when asked).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class PoseError(ValueError):
    """Raised for inputs a similarity cannot be fitted to (too few points, bad shapes)."""


@dataclass(frozen=True)
class Pose:
    """DESIGN.md's CSV pose: the similarity from the placement frame about ``center``."""

    tx: float = 0.0
    ty: float = 0.0
    scale: float = 1.0
    roll_deg: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)

    @property
    def matrix(self) -> np.ndarray:
        """2×2 linear part ``scale · R_img(roll)``."""
        return self.scale * rot_img(self.roll_deg)

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (float(self.tx), float(self.ty), float(self.scale), float(self.roll_deg))

    def apply(self, p: np.ndarray) -> np.ndarray:
        """(…, 2) placement-frame px → frame px."""
        c = np.asarray(self.center, dtype=np.float64)
        return c + np.array([self.tx, self.ty]) + (np.asarray(p, dtype=np.float64) - c) @ self.matrix.T

    def inverse_apply(self, q: np.ndarray) -> np.ndarray:
        """(…, 2) frame px → placement-frame px."""
        c = np.asarray(self.center, dtype=np.float64)
        d = np.asarray(q, dtype=np.float64) - c - np.array([self.tx, self.ty])
        return c + d @ np.linalg.inv(self.matrix).T

    def affine(self) -> np.ndarray:
        """2×3 matrix for ``cv2.warpAffine`` (placement px → frame px)."""
        c = np.asarray(self.center, dtype=np.float64)
        A = self.matrix
        return np.hstack([A, (c + np.array([self.tx, self.ty]) - A @ c)[:, None]])


def rot_img(roll_deg: float) -> np.ndarray:
    """``R_img(θ)``: counter-clockwise *as seen* in an image with y pointing down."""
    t = np.deg2rad(roll_deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, s], [-s, c]])


def _as_info(info, n: int) -> np.ndarray:
    """Per-point information ``(a, b, c)`` of ``[[a, b], [b, c]]`` (n, 3) from None / (n,) scalars /
    (n, 3) / (n, 2, 2) (whose symmetric part is taken: the quadratic form's own)."""
    if info is None:
        return np.tile([1.0, 0.0, 1.0], (n, 1))
    info = np.asarray(info, dtype=np.float64)
    if info.shape == (n,):
        return np.stack([info, np.zeros(n), info], 1)
    if info.shape == (n, 3):
        return info.copy()
    if info.shape == (n, 2, 2):
        return np.stack([info[:, 0, 0], 0.5 * (info[:, 0, 1] + info[:, 1, 0]), info[:, 1, 1]], 1)
    raise PoseError(f"information weights must be (n,), (n,3) or (n,2,2) for n={n}, got {info.shape}")


def _wls(src_c: np.ndarray, dst_c: np.ndarray, W: np.ndarray) -> np.ndarray:
    """One weighted least-squares solve for (tx, ty, α, β) with 2×2 weights per point.

    ``W`` is (n, 3): ``(a, b, c)`` of the symmetric ``[[a, b], [b, c]]``.  Each point's Jacobian
    rows are ``r₀ = (1, 0, x, y)`` and ``r₁ = (0, 1, y, −x)``, so the normal matrix
    ``Σ JᵀWJ = R₀ᵀ(aR₀ + bR₁) + R₁ᵀ(bR₀ + cR₁)`` is four small products (no (n, 2, 4) tensors).
    """
    x, y = src_c[:, 0], src_c[:, 1]
    n = len(x)
    a, b, c = W[:, 0:1], W[:, 1:2], W[:, 2:3]
    R0 = np.zeros((n, 4))
    R1 = np.zeros((n, 4))
    R0[:, 0] = 1.0
    R1[:, 1] = 1.0
    R0[:, 2], R0[:, 3] = x, y
    R1[:, 2], R1[:, 3] = y, -x
    A0 = a * R0 + b * R1          # rows of W J (first and second components)
    A1 = b * R0 + c * R1
    N = R0.T @ A0 + R1.T @ A1
    rhs = A0.T @ dst_c[:, 0] + A1.T @ dst_c[:, 1]
    return np.linalg.solve(N + 1e-12 * np.trace(N) * np.eye(4), rhs)


def _params_to_pose(p: np.ndarray, center) -> Pose:
    tx, ty, a, b = p
    return Pose(float(tx), float(ty), float(np.hypot(a, b)), float(np.rad2deg(np.arctan2(b, a))),
                (float(center[0]), float(center[1])))


def _ransac_seed(src_c, dst_c, rng, iters, thresh):
    """Best 2-point similarity by inlier count (squared px residual < thresh²)."""
    n = len(src_c)
    i = rng.integers(0, n, size=(iters, 2))
    i = i[i[:, 0] != i[:, 1]]
    ds = src_c[i[:, 1]] - src_c[i[:, 0]]
    dd = dst_c[i[:, 1]] - dst_c[i[:, 0]]
    den = (ds ** 2).sum(1)
    ok = den > 1e-9
    ds, dd, den, i = ds[ok], dd[ok], den[ok], i[ok]
    # [dd] = [[α, β], [−β, α]] ds  →  α = (ds·dd)/|ds|², β = (ds_y dd_x − ds_x dd_y)/|ds|²
    a = (ds * dd).sum(1) / den
    b = (ds[:, 1] * dd[:, 0] - ds[:, 0] * dd[:, 1]) / den
    s0 = src_c[i[:, 0]]
    t = dst_c[i[:, 0]] - np.stack([a * s0[:, 0] + b * s0[:, 1], -b * s0[:, 0] + a * s0[:, 1]], 1)
    pred_x = t[:, None, 0] + a[:, None] * src_c[None, :, 0] + b[:, None] * src_c[None, :, 1]
    pred_y = t[:, None, 1] - b[:, None] * src_c[None, :, 0] + a[:, None] * src_c[None, :, 1]
    r2 = (pred_x - dst_c[None, :, 0]) ** 2 + (pred_y - dst_c[None, :, 1]) ** 2
    best = int(np.argmax((r2 < thresh ** 2).sum(1)))
    return r2[best] < thresh ** 2


def fit_similarity(src: np.ndarray, dst: np.ndarray, center=None, info=None, *, huber: float = 2.0,
                   iterations: int = 10, ransac: bool = False, ransac_thresh_px: float = 2.0,
                   seed: int = 0) -> tuple[Pose, np.ndarray]:
    """Robust similarity ``dst ≈ c + t + s R_img(θ) (src − c)`` (§8.4 extension).

    Parameters
    ----------
    src, dst : (n, 2) float
        Placement-frame positions of the fixed nodes and their tracked positions in this frame (px).
    center : (2,) or None
        ``c`` of DESIGN.md's pose (the fixed nodes' centroid at placement); default ``src.mean(0)``.
    info : None, (n,), (n, 3) or (n, 2, 2)
        Inverse measurement covariance per point (e.g. the mapped flow's Λm⁻¹); (n,3) is (a, b, c)
        of ``[[a, b], [b, c]]``.  Zero information drops a point.
    huber : float
        Huber threshold on the Mahalanobis residual (in σ units) for the IRLS re-weighting.
    iterations : int
        IRLS re-weighting passes at most (they stop early once the weights settle).
    ransac : bool
        Seed the IRLS with the inliers of a 2-point RANSAC (heavy outlier fractions).
    ransac_thresh_px : float
        A RANSAC hypothesis's inlier radius (px).
    seed : int
        The RANSAC sampler's seed (the fit is reproducible).

    Returns
    -------
    pose : Pose
    weights : (n,) float
        Final robust weights in [0, 1] (0 = rejected).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 2 or src.shape != dst.shape:
        raise PoseError(f"src and dst must both be (n, 2), got {src.shape} and {dst.shape}")
    W0 = _as_info(info, len(src))
    good = np.isfinite(src).all(1) & np.isfinite(dst).all(1) & np.isfinite(W0).all(1)
    good &= W0[:, 0] + W0[:, 2] > 0
    if good.sum() < 2:
        raise PoseError(f"a similarity needs at least 2 points with information, got {int(good.sum())}")
    c = src[good].mean(0) if center is None else np.asarray(center, dtype=np.float64)
    sc, dc = src[good] - c, dst[good] - c
    W = W0[good]
    rw = np.ones(len(sc))
    gate = None
    if ransac and len(sc) >= 3:
        inl = _ransac_seed(sc, dc, np.random.default_rng(seed), 200, ransac_thresh_px)
        if inl.sum() >= 2:
            rw = inl.astype(np.float64)
            gate = 3.0 * ransac_thresh_px
    p = _wls(sc, dc, W * rw[:, None])
    for _ in range(iterations):
        a, b = p[2], p[3]
        pred = p[:2] + np.stack([a * sc[:, 0] + b * sc[:, 1], -b * sc[:, 0] + a * sc[:, 1]], 1)
        r = dc - pred
        rx, ry = r[:, 0], r[:, 1]
        m = np.sqrt(np.maximum(W[:, 0] * rx * rx + 2.0 * W[:, 1] * rx * ry + W[:, 2] * ry * ry, 0.0))
        # Scale the Mahalanobis residual by a robust spread (MAD) so the Huber knee adapts to flow
        # covariances that are mis-calibrated by a constant factor.
        keep = np.ones(len(m), bool) if gate is None else np.hypot(r[:, 0], r[:, 1]) < gate
        if keep.sum() < 2:
            keep[:] = True
        spread = max(1.4826 * np.median(m[keep]), 1e-6)
        z = m / spread
        # Huber weights; after a RANSAC seed, points beyond the pixel gate are rejected outright
        # (Huber alone never fully discards a gross outlier).
        new = np.where(z <= huber, 1.0, huber / np.maximum(z, 1e-12)) * keep
        if np.all(np.abs(new - rw) <= 1e-4 + 1e-5 * np.abs(rw)):     # np.allclose, without its overhead
            break
        rw = new
        p = _wls(sc, dc, W * rw[:, None])
    weights = np.zeros(len(src))
    weights[good] = rw
    return _params_to_pose(p, c), weights
