"""Tests of the probabilistic coarse-to-fine flow (thesis ch. 3, solver/flow.py).

Images come from scikit-image (astronaut) and synthetic warps made here; the ground truth of a warp
is exact (frame 1 is rendered from the same continuous image at the inverse-warped positions).
"""
from __future__ import annotations

import numpy as np
import pytest
import cv2
import skimage.data

from solver import flow as F
from solver.flow import estimate_flow

RNG_SEED = 7


# --------------------------------------------------------------------------------------------------
# synthetic data
# --------------------------------------------------------------------------------------------------

_ASTRONAUT = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
SIZE = 320           # test frames are SIZE x SIZE
# "full": the whole 512x512 astronaut (texture everywhere); "face": her head, rows 0:256 and
# columns 128:384 magnified x1.25 -- skin, hair and background like the face box of a video frame.
_SOURCES = {"full": (_ASTRONAUT, 512.0 / SIZE, 0.0), "face": (_ASTRONAUT[:256], 256.0 / SIZE, 128.0)}


def _render(px, py, gain=1.0, src="full"):
    """Sample the continuous (bicubic) source image at test-frame coordinates (px, py)."""
    img, s, ox = _SOURCES[src]
    out = cv2.remap(img, (px * s + ox).astype(np.float32), (py * s).astype(np.float32), cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_REFLECT101)
    return np.clip(out * np.float32(0.8 * gain), 0.0, 1.0)   # x0.8: a x1.1 gain does not saturate


def _field(X, Y, kind):
    if kind == "translation":
        return np.full_like(X, 1.37), np.full_like(X, -0.81)
    if kind == "bump":        # a motion local on the scale of a flow window (a brow's inner end)
        g = np.exp(-((X - 160) ** 2 + (Y - 150) ** 2) / (2 * 6.0 ** 2))
        return 2.0 * g, -1.0 * g
    # smooth non-rigid warp: translation + two broad bumps + a slow swirl (|flow| <= ~3.5 px)
    u = 0.9 + 1.6 * np.exp(-(((X - 120) / 40) ** 2 + ((Y - 140) / 50) ** 2)) \
        + 0.6 * np.sin(2 * np.pi * Y / SIZE)
    v = -0.5 - 1.4 * np.exp(-(((X - 210) / 45) ** 2 + ((Y - 200) / 40) ** 2)) \
        + 0.6 * np.sin(2 * np.pi * X / SIZE)
    return u, v


def make_pair(kind="warp", noise=0.0, gain=1.0, seed=RNG_SEED, src="full"):
    """(prev, next, gt_flow) with prev(x) = R(x), next(y) = R(y - M(y)), flow x -> y = x + M(y)."""
    Y, X = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    f0 = _render(X, Y, src=src)
    U, V = _field(X, Y, kind)
    f1 = _render(X - U, Y - V, gain, src=src)
    yx, yy = X + U, Y + V
    for _ in range(60):                      # solve y = x + M(y) by fixed-point iteration
        mu, mv = _field(yx, yy, kind)
        yx, yy = X + mu, Y + mv
    gt = np.stack([yx - X, yy - Y], -1)
    rng = np.random.default_rng(seed)
    frames = []
    for f in (f0, f1):
        if noise:
            f = np.clip(np.rint(f * 255.0 + rng.normal(0.0, noise, f.shape)), 0, 255).astype(np.uint8)
        frames.append(f.astype(np.float32) if f.dtype != np.uint8 else f)
    return frames[0], frames[1], gt


def _epe(flow, gt, margin=16):
    d = flow.astype(np.float64) - gt
    e = np.sqrt((d * d).sum(-1))
    return e[margin:-margin, margin:-margin]


def _assert_valid(flow, cov, shape):
    assert flow.shape == shape + (2,) and cov.shape == shape + (3,)
    assert flow.dtype == np.float32 and cov.dtype == np.float32
    assert np.isfinite(flow).all() and np.isfinite(cov).all()
    c11, c12, c22 = cov[..., 0].astype(np.float64), cov[..., 1].astype(np.float64), cov[..., 2].astype(np.float64)
    assert (c11 > 0).all() and (c22 > 0).all() and (c11 * c22 - c12 * c12 > 0).all()


@pytest.fixture(scope="module")
def warp_noisy_face():
    a, b, gt = make_pair("warp", noise=1.5, src="face")
    flow, cov = estimate_flow(a, b)
    return a, b, gt, flow, cov


# --------------------------------------------------------------------------------------------------
# Eq. 3.5 and Eq. 3.12-3.13 against hand-built gradients
# --------------------------------------------------------------------------------------------------

def test_eq35_posterior_hand_built():
    # three pixel constraints consistent with v0 = (0.5, -0.25): ft = -f_s . v0
    fx = np.array([1.0, 0.0, 0.6])
    fy = np.array([0.0, 2.0, 0.8])
    v0 = np.array([0.5, -0.25])
    ft = -(fx * v0[0] + fy * v0[1])
    lv, lft, lp = 0.01, 0.04, 9.0
    v, cov = F.bayes_posterior(fx, fy, ft, lv, lft, np.eye(2) * lp)
    # by hand: weights 1/(λv|fs|²+λft) = 1/0.05, 1/0.08, 1/0.05
    w = np.array([1 / 0.05, 1 / 0.08, 1 / 0.05])
    j11 = w[0] * 1.0 + w[2] * 0.36 + 1 / lp
    j12 = w[2] * 0.48
    j22 = w[1] * 4.0 + w[2] * 0.64 + 1 / lp
    det = j11 * j22 - j12 * j12
    c = np.array([[j22, -j12], [-j12, j11]]) / det
    b = np.array([w[0] * 1.0 * ft[0] + w[2] * 0.6 * ft[2], w[1] * 2.0 * ft[1] + w[2] * 0.8 * ft[2]])
    np.testing.assert_allclose(cov, c, rtol=0, atol=1e-10)
    np.testing.assert_allclose(v, -c @ b, rtol=0, atol=1e-10)
    # a vague prior recovers the consistent motion; a single gradient direction stays uncertain
    v_vague, _ = F.bayes_posterior(fx, fy, ft, lv, lft, np.eye(2) * 1e9)
    np.testing.assert_allclose(v_vague, v0, atol=1e-6)
    _, c1 = F.bayes_posterior(np.ones(4), np.zeros(4), np.zeros(4), lv, lft, np.eye(2) * lp)
    assert c1[1, 1] == pytest.approx(lp) and c1[0, 0] == pytest.approx(1 / (4 / (lv + lft) + 1 / lp))


def test_eq312_313_equal_kalman_gain_form():
    """Update form (Eq. 3.12-3.13) = Kalman gain form (Eq. 3.10) for one measurement."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        fs = rng.normal(0, 1, 2)
        ftw = rng.normal(0, 0.5)
        vc = rng.normal(0, 1, 2)
        A = rng.normal(0, 0.3, (2, 2))
        cc = A @ A.T + 0.05 * np.eye(2)
        lv, lft, l0 = 0.02, 0.01, 0.3
        v, cov = F.kalman_scale_update(vc, cc, fs[:1], fs[1:], [ftw], lv, lft, l0)
        Lp = 4.0 * cc + l0 * np.eye(2)            # Λ' = E Λv Eᵀ + Λ0 (flow x2 per level)
        R = lv * fs @ fs + lft                    # measurement noise of Eq. 3.9
        K = Lp @ fs / (fs @ Lp @ fs + R)
        nu = -ftw                                 # Eq. 3.11: innovation = -warped f_t
        np.testing.assert_allclose(v, 2.0 * vc + K * nu, atol=1e-5)
        np.testing.assert_allclose(cov, Lp - np.outer(K, fs) @ Lp, atol=1e-5)


@pytest.mark.parametrize("window", ["gauss", "tent"])
def test_engine_matches_eq312_313_at_pixels(window):
    """The vectorised level update equals the per-pixel reference on real image derivatives."""
    a, b, _ = make_pair("translation", noise=1.5)
    a = a.astype(np.float32) / 255.0
    b = b.astype(np.float32) / 255.0
    h, w = a.shape
    sigma, lv, lft, l0 = 3.0, 0.02, 1e-4, 0.5
    o = F._options(dict(window=window, sigma=sigma, lambda_v=lv, coupling=1.0, misfit=False,
                                  correlation=False))
    rng = np.random.default_rng(1)
    c_coarse = np.array([[0.04, 0.01], [0.01, 0.09]])
    v_coarse = np.array([0.3, -0.2])
    # the level sees the prediction E v̂ = 0 here (frames not pre-warped), prior Λ' = 4Λc + λ0
    P = tuple(np.full((h, w), x, np.float32) for x in
              (4 * c_coarse[0, 0] + l0, 4 * c_coarse[0, 1], 4 * c_coarse[1, 1] + l0))
    z = np.zeros((h, w), np.float32)
    vx, vy, c11, c12, c22 = F._level(a, b, z, z, P, 1, sigma, np.float32(lft), o)
    fx, fy, ft = F.derivatives(a, b)
    win = F.window_weights(sigma, window)
    r = win.shape[0] // 2
    for _ in range(6):
        y, x = rng.integers(r + 5, h - r - 5, 2)
        sl = (slice(y - r, y + r + 1), slice(x - r, x + r + 1))
        v, cov = F.kalman_scale_update(0 * v_coarse, c_coarse, fx[sl], fy[sl], ft[sl], lv, lft, l0,
                                       window=win)
        np.testing.assert_allclose([vx[y, x], vy[y, x]], v, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose([c11[y, x], c12[y, x], c22[y, x]], [cov[0, 0], cov[0, 1], cov[1, 1]],
                                   rtol=1e-4, atol=1e-7)


# --------------------------------------------------------------------------------------------------
# behaviour
# --------------------------------------------------------------------------------------------------

def test_zero_motion():
    a, _, _ = make_pair("translation")
    flow, cov = estimate_flow(a, a.copy())
    _assert_valid(flow, cov, a.shape)
    assert np.abs(flow).sum(-1).mean() <= 0.01
    n0, n1, _ = make_pair("translation", noise=1.5)
    n1 = np.clip(n0.astype(np.float64) + np.random.default_rng(5).normal(0, 1.5, n0.shape), 0, 255)
    flow, cov = estimate_flow(n0, n1.round().astype(np.uint8))
    assert np.hypot(flow[..., 0], flow[..., 1]).mean() <= 0.05


@pytest.mark.parametrize("kind", ["translation", "warp"])
def test_known_motion_recovered(kind):
    a, b, gt = make_pair(kind, noise=1.5)
    flow, cov = estimate_flow(a, b)
    _assert_valid(flow, cov, a.shape)
    e = _epe(flow, gt)
    assert e.mean() <= 0.1, e.mean()
    assert np.percentile(e, 95) <= 0.3, np.percentile(e, 95)


def test_brightness_gain_robust():
    a, b, gt = make_pair("warp", noise=1.5)
    a2, b2, _ = make_pair("warp", noise=1.5, gain=1.1)
    e0 = _epe(estimate_flow(a, b)[0], gt).mean()
    e1 = _epe(estimate_flow(a2, b2)[0], gt).mean()
    assert e1 <= 1.5 * e0, (e0, e1)


def test_textureless_region_gets_large_variance():
    a, b, _ = make_pair("translation")
    a, b = a.copy(), b.copy()
    a[:, 200:] = 0.5        # right part: no texture at all
    b[:, 200:] = 0.5
    flow, cov = estimate_flow(a, b)
    _assert_valid(flow, cov, a.shape)
    var = cov[..., 0] + cov[..., 2]
    flat = var[40:-40, 260:]
    textured = var[40:-40, 40:150]
    assert flat.min() >= 1.0
    assert np.median(flat) >= 100 * np.median(textured)


@pytest.mark.parametrize("case", ["black", "white", "tiny", "thin", "noise", "huge_motion", "float_edges"])
def test_never_nan_or_inf(case):
    rng = np.random.default_rng(11)
    if case == "black":
        a = b = np.zeros((64, 80), np.uint8)
    elif case == "white":
        a, b = np.full((64, 80), 255, np.uint8), np.full((64, 80), 255, np.uint8)
    elif case == "tiny":
        a, b = rng.integers(0, 256, (3, 3), dtype=np.uint8), rng.integers(0, 256, (3, 3), dtype=np.uint8)
    elif case == "thin":
        a, b = rng.integers(0, 256, (1, 50), dtype=np.uint8), rng.integers(0, 256, (1, 50), dtype=np.uint8)
    elif case == "noise":
        a, b = rng.integers(0, 256, (96, 128), dtype=np.uint8), rng.integers(0, 256, (96, 128), dtype=np.uint8)
    elif case == "huge_motion":
        a, _, _ = make_pair("translation")
        b = np.roll(a, (60, -90), (0, 1))
    else:
        a = (rng.random((70, 90)) > 0.5).astype(np.float32)     # exactly 0 and 1
        b = np.roll(a, 2, 1)
    flow, cov = estimate_flow(a, b)
    _assert_valid(flow, cov, a.shape)


@pytest.mark.parametrize("bad", [
    lambda a: (a[..., None].repeat(3, -1), a),             # colour frame
    lambda a: (a[..., None], a[..., None]),                  # (H, W, 1)
    lambda a: (a.astype(np.float64), a.astype(np.float64)),  # wrong dtype
    lambda a: (a.astype(np.int16), a.astype(np.int16)),
    lambda a: (a, a[:-1]),                                   # mismatch
    lambda a: (np.zeros((0, 10), np.uint8), np.zeros((0, 10), np.uint8)),   # empty
    lambda a: (a.astype(np.float32), a.astype(np.float32)),  # float32 not in [0, 1] (0..255)
    lambda a: (np.full((20, 20), np.nan, np.float32), np.zeros((20, 20), np.float32)),
    lambda a: (a.ravel(), a.ravel()),                        # 1-D
    lambda a: (a.tolist(), a.tolist()),                      # not an array
])
def test_bad_input_raises_valueerror(bad):
    a = np.random.default_rng(0).integers(0, 256, (40, 50), dtype=np.uint8)
    p, n = bad(a)
    with pytest.raises(ValueError):
        estimate_flow(p, n)


def test_bad_options_raise():
    a = np.zeros((40, 50), np.uint8)
    with pytest.raises(ValueError):
        estimate_flow(a, a, levels=0)
    with pytest.raises(ValueError):
        estimate_flow(a, a, roi=(60, 60, 80, 80))
    with pytest.raises(ValueError):
        estimate_flow(a, a, window="hann")
    with pytest.raises(ValueError):
        estimate_flow(a, a, warps=0)
    with pytest.raises(TypeError):
        estimate_flow(a, a, no_such_option=1)


def test_levels_lowered_to_16px():
    assert F.num_levels((250, 250), 5) == 4       # 250/16 < 16
    assert F.num_levels((380, 450), 5) == 5
    assert F.num_levels((20, 30), 5) == 1
    assert F.num_levels((320, 320), 1) == 1
    a, b, gt = make_pair("translation", noise=1.5)
    small_a, small_b = a[:40, :60], b[:40, :60]
    flow, cov = estimate_flow(small_a, small_b, 9)
    _assert_valid(flow, cov, small_a.shape)


def test_roi_matches_full_frame():
    a, b, gt = make_pair("warp", noise=1.5)
    full, cfull = estimate_flow(a, b)
    x0, y0, x1, y1 = 70, 50, 260, 250
    flow, cov = estimate_flow(a, b, roi=(x0, y0, x1, y1))
    _assert_valid(flow, cov, a.shape)
    m = 16
    inner = (slice(y0 + m, y1 - m), slice(x0 + m, x1 - m))
    assert np.abs(flow[inner] - full[inner]).max() <= 0.05
    outside = np.ones(a.shape, bool)
    outside[y0:y1, x0:x1] = False
    assert (flow[outside] == 0).all()
    assert (cov[outside][:, 0] == F.ROI_VARIANCE).all() and (cov[outside][:, 2] == F.ROI_VARIANCE).all()
    assert (cov[outside][:, 1] == 0).all()


def test_covariance_calibrated_on_own_warp(warp_noisy_face):
    """85-99% of the errors inside their 95% ellipse; predicted σ ranks the errors (ρ >= 0.5).

    On the face frames: where the texture is uniform everywhere (the "full" frames) the predicted σ
    hardly varies and a rank correlation measures little; skin next to hair and eyes is the case
    the covariance is for.
    """
    from scipy.stats import spearmanr

    a, b, gt, flow, cov = warp_noisy_face
    _assert_valid(flow, cov, a.shape)
    m = 16
    d = (flow.astype(np.float64) - gt)[m:-m, m:-m]
    c = cov.astype(np.float64)[m:-m, m:-m]
    c11, c12, c22 = c[..., 0], c[..., 1], c[..., 2]
    det = c11 * c22 - c12 * c12
    m2 = (c22 * d[..., 0] ** 2 - 2 * c12 * d[..., 0] * d[..., 1] + c11 * d[..., 1] ** 2) / det
    inside = (m2 <= 5.991).mean()               # chi-square(2) 95% quantile
    assert 0.85 <= inside <= 0.99, inside
    rho = spearmanr(np.sqrt(c11 + c22).ravel(), np.sqrt((d * d).sum(-1)).ravel())[0]
    assert rho >= 0.5, rho


# --------------------------------------------------------------------------------------------------
# edge-aware window and out-of-frame constraints (module docstring: ``edge``, ``drop_outside``)
# --------------------------------------------------------------------------------------------------

_CAMERA = skimage.data.camera().astype(np.float32) / 255.0
_BOX = (80, 64, 176, 192)        # x0, y0, x1, y1 of the foreground object


def two_motion_pair(ufg=2.5, ubg=-2.5, size=256, noise=1.0, seed=3):
    """A bright textured object (astronaut's face) moving by ``ufg`` px over a darker textured
    background (camera man) moving by ``ubg``: a motion edge on an intensity edge, as an object's
    outline.  Returns (prev, next, gt flow, distance of each pixel to the object's edge, visible)."""
    Y, X = np.mgrid[0:size, 0:size].astype(np.float32)

    def bg(px, py):
        return 0.05 + 0.5 * cv2.remap(_CAMERA, px + 120, py + 200, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT101)

    def fg(px, py):
        return 0.4 + 0.6 * cv2.remap(_ASTRONAUT, px + 120, py, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT101)

    x0, y0, x1, y1 = _BOX
    in0 = (X >= x0) & (X < x1) & (Y >= y0) & (Y < y1)
    in1 = (X - ufg >= x0) & (X - ufg < x1) & (Y >= y0) & (Y < y1)
    f0 = np.where(in0, fg(X, Y), bg(X, Y))
    f1 = np.where(in1, fg(X - ufg, Y), bg(X - ubg, Y))
    gt = np.zeros((size, size, 2))
    gt[..., 0] = np.where(in0, ufg, ubg)
    # background pixels that the object covers in the next frame have no true match
    visible = in0 | ~((X + ubg >= x0 - 1) & (X + ubg < x1 + 1) & (Y >= y0) & (Y < y1))
    m = in0.astype(np.uint8)
    dist = cv2.distanceTransform(m, cv2.DIST_L2, 3) + cv2.distanceTransform(1 - m, cv2.DIST_L2, 3)
    rng = np.random.default_rng(seed)
    frames = [np.clip(np.rint(255 * np.clip(f, 0, 1) + rng.normal(0, noise, f.shape)), 0, 255).astype(np.uint8)
              for f in (f0, f1)]
    return frames[0], frames[1], gt, dist, visible


def test_edge_aware_window_sharpens_motion_edge():
    """Windows that fall across intensity edges (``edge``) mix the object's and the background's
    motions less than the plain tent: lower EPE in the 4-20 px band around the object's outline
    (measured 0.88x) and much lower beyond it (0.66x: coarse levels no longer spill the object's
    motion into the background), with a valid covariance."""
    a, b, gt, dist, visible = two_motion_pair()
    core = np.zeros(a.shape, bool)
    core[16:-16, 16:-16] = True
    core &= visible
    err = {}
    for name, opts in (("edge", {}), ("plain", dict(edge=None))):
        flow, cov = estimate_flow(a, b, **opts)
        _assert_valid(flow, cov, a.shape)
        e = np.sqrt(((flow.astype(np.float64) - gt) ** 2).sum(-1))
        err[name] = (e[core & (dist >= 4) & (dist < 20)].mean(), e[core & (dist >= 20)].mean())
    assert err["edge"][0] <= 0.93 * err["plain"][0], err
    assert err["edge"][1] <= 0.8 * err["plain"][1], err
    # the object's and the background's own motions are still recovered away from the edge
    flow, _ = estimate_flow(a, b)
    np.testing.assert_allclose(np.median(flow[100:160, 110:150], axis=(0, 1)), [2.5, 0.0], atol=0.1)
    np.testing.assert_allclose(np.median(flow[215:240, 20:60], axis=(0, 1)), [-2.5, 0.0], atol=0.1)


def test_edge_window_count_matches_flat_kernel():
    """The edge-aware window's constraint count is 1/peak of its flat-image kernel (as the tent's
    n² is), and it is more peaked than the tent of the same σ."""
    for s in (1.75, 3.5, 7.0):
        n = float(F._dt_count(s))
        r = int(8 * s) + 3
        flat = np.full((2 * r + 1, 2 * r + 1), 0.5, np.float32)
        imp = np.zeros_like(flat)
        imp[r, r] = 1.0
        k = cv2.ximgproc.dtFilter(flat, imp, s, 1.0, mode=cv2.ximgproc.DTF_RF, numIters=F._EDGE_ITERS)
        assert k.sum() == pytest.approx(1.0, abs=1e-3)            # a normalised (weighted-mean) window
        assert n == pytest.approx(1.0 / k[r, r], rel=1e-3)
        _, n_tent = F._window(s, "tent")
        assert 0.3 * n_tent < n < n_tent


def test_out_of_frame_constraints_dropped():
    """A 9 px translation moves a strip of prev outside next: with those constraints dropped
    (default) they no longer pull the windows next to the border towards the replicated border's
    motion (zero).  Measured: half the error of ``drop_outside=False`` in the 30 px beside the strip."""
    a, _, _ = make_pair("translation")
    shift = 9.0
    h, w = a.shape
    M = np.float32([[1, 0, shift], [0, 1, 0]])
    b = cv2.warpAffine(a, M, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    strip = (slice(40, -40), slice(w - 40, w - 10))   # beside the strip whose match is outside next
    inner = (slice(40, -40), slice(40, w - 40))
    f_drop, cov = estimate_flow(a, b)
    _assert_valid(f_drop, cov, a.shape)
    f_keep, _ = estimate_flow(a, b, drop_outside=False)
    e_drop = np.abs(f_drop[strip][..., 0] - shift).mean()
    e_keep = np.abs(f_keep[strip][..., 0] - shift).mean()
    assert e_drop <= 0.6 * e_keep, (e_drop, e_keep)
    assert np.abs(f_drop[inner][..., 0] - shift).mean() <= 0.1


def test_edge_option_validated():
    a = np.zeros((40, 50), np.uint8)
    for bad in (0.0, -1.0, float("nan"), "x", (0.5, -0.2)):
        with pytest.raises(ValueError):
            estimate_flow(a, a, edge=bad)
    flow, cov = estimate_flow(a, a, edge=(0.5, None))     # plain window on the coarser levels
    _assert_valid(flow, cov, a.shape)


def test_variational_refinement_recovers_a_local_motion():
    """``refine``: the windowed estimate averages a motion local on the window's scale; the
    variational refinement recovers it (full frame and roi) and leaves the covariance alone."""
    a, b, gt = make_pair("bump", noise=1.0, src="face")       # on her face's skin
    bump = (slice(144, 157), slice(154, 167))
    opts = {"edge": None, "sigma": (5.0, 7.0)}
    plain, cov = estimate_flow(a, b, 4, **opts)
    refined, cov_r = estimate_flow(a, b, 4, refine=10.0, **opts)
    _assert_valid(refined, cov_r, a.shape)
    assert np.array_equal(cov, cov_r)
    def bump_epe(flow):
        return np.sqrt(((flow[bump].astype(np.float64) - gt[bump]) ** 2).sum(-1)).mean()

    e_plain, e_ref = bump_epe(plain), bump_epe(refined)
    assert e_ref <= 0.8 * e_plain, (e_plain, e_ref)
    assert _epe(refined, gt).mean() <= _epe(plain, gt).mean()        # no worse elsewhere
    roi = (110, 100, 210, 200)
    plain_roi, _ = estimate_flow(a, b, 4, roi=roi, **opts)
    refined_roi, _ = estimate_flow(a, b, 4, roi=roi, refine=10.0, **opts)
    assert bump_epe(refined_roi) <= 0.8 * bump_epe(plain_roi), (bump_epe(plain_roi), bump_epe(refined_roi))
    assert (refined_roi[:roi[1]] == 0).all()                          # still nothing outside the box


def test_refine_option_validated():
    a = np.zeros((40, 50), np.uint8)
    for bad in (0.0, -1.0, float("nan"), "x", True):
        with pytest.raises(ValueError):
            estimate_flow(a, a, refine=bad)
    flow, cov = estimate_flow(a, a, refine=5)
    _assert_valid(flow, cov, a.shape)


def test_out_of_frame_strips_equal_per_pixel_test():
    """The border-strip test of _outside finds exactly the pixels a per-pixel test finds (the maps
    are grid + E v with |E v| bounded by v's range), for smooth and rough fields of either sign."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        h, w = (int(x) for x in rng.integers(4, 70, 2))
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        s = rng.uniform(0.0, 8.0)
        vx = (rng.standard_normal((h, w)) * s + rng.uniform(-4, 4)).astype(np.float32)
        vy = (rng.standard_normal((h, w)) * s + rng.uniform(-4, 4)).astype(np.float32)
        mx, my = cv2.add(gx, vx), cv2.add(gy, vy)
        expected = ~((mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1))
        found = np.zeros((h, w), bool)
        for sl, out in F._outside(mx, my, vx, vy):
            found[sl] |= out
        assert (found == expected).all()


def test_results_do_not_share_scratch_memory():
    """The level loop reuses per-thread scratch images between calls; a result must never be one
    of them: a second call (same shapes, other frames) leaves the first call's outputs untouched,
    and repeating a call gives identical outputs."""
    a, b, _ = make_pair("warp", noise=1.5)
    c, d, _ = make_pair("translation", noise=1.5, seed=11)
    for kw in ({}, dict(edge=None), dict(roi=(40, 30, 250, 290))):
        f1, c1 = estimate_flow(a, b, **kw)
        keep = f1.copy(), c1.copy()
        estimate_flow(c, d, **kw)
        assert np.array_equal(f1, keep[0]) and np.array_equal(c1, keep[1])
        f2, c2 = estimate_flow(a, b, **kw)
        assert np.array_equal(f1, f2) and np.array_equal(c1, c2)
