"""Probabilistic coarse-to-fine optical flow with per-pixel covariances (Essa 1995, ch. 3 and §7.1).

The method is Simoncelli's Bayesian gradient flow as the thesis adopts it:

* **Measurement model (Eq. 3.3).**  The gradient constraint ``f_s·v + f_t = 0`` holds up to
  independent zero-mean Gaussian noises: a velocity deviation ``n_v ~ N(0, λv I)`` (px², how far a
  pixel's motion departs from the window's flow) and a temporal-derivative noise
  ``n_ft ~ N(0, λft)`` (the image noise as it appears in the measured ``f_t``).  One pixel's
  constraint has variance ``λv‖f_s‖² + λft``.
* **Gaussian posterior (Eq. 3.4–3.6).**  Summing a window's constraints gives the information
  ``Σ J/(λv‖f_s‖²+λft) + Λp⁻¹`` and the mean ``v̂ = -Λv Σ b/(λv‖f_s‖²+λft)``, ``J = f_s f_sᵀ``,
  ``b = f_s f_t``, solved in closed form (2×2 inverse) at every pixel (:func:`bayes_posterior`).
  ``f_s`` is the symmetric gradient (mean of both frames' gradients), from Simoncelli–Farid's 5-tap
  matched derivative/prefilter pair; ``f_t`` is prefiltered with the same 5-tap filter.
* **Laplacian pyramid with warping (Eq. 3.7, §7.1).**  Band-pass levels (Gaussian level minus the
  expanded next-coarser one; the coarsest stays low-pass).  At each level the second frame is
  warped back by the current flow with bicubic interpolation (``cv2.remap(INTER_CUBIC)``) and the
  innovation is the warped temporal derivative (Eq. 3.11).  Band-pass levels also make the flow
  insensitive to brightness changes; a robust global gain/offset (intensity quantiles) removes the
  rest before the pyramid (``normalize``).
* **Kalman filter over scale (Eq. 3.8–3.13).**  The coarse posterior, expanded (``E(l)`` = Burt–
  Adelson ``pyrUp``, aligned with ``pyrDown``'s sampling; flow ×2) is the prediction of the finer
  level, with covariance ``Λ' = 4·E Λv Eᵀ + Λ0`` (per-pixel 2×2; correlations between neighbouring
  pixels dropped as the thesis does); the update is the information form Eq. 3.12–3.13
  (:func:`kalman_scale_update`).  Several warps per level are the *iterated* Kalman update: the
  prediction stays ``(E v̂, Λ')`` and the measurements are re-linearised about the latest estimate.
  The coarsest level's prior is ``N(0, Λp)``.

Noise parameters, all with a physical meaning and none fitted to benchmark errors (defaults in
:data:`DEFAULTS`; the tunable ones — window, warps, λ0, coupling, edge — were chosen for EPE and
speed by ``benchmarks/bench_flow.py`` on the flowbench sets):

* ``lambda_ft`` – the variance of the image noise per pixel and frame difference (intensities in
  [0, 1]).  ``None`` (default) measures it on ``prev``: ``2σn²`` with σn from Immerkær's robust noise
  estimator (1996), floored at 8-bit quantisation (1/12 LSB² per frame).  A level's λft is that
  times the level's *noise gain* — the per-pixel variance that unit white noise has after the same
  pyramid and prefilter (measured once on a white-noise image, :func:`_noise_gain`).
* ``lambda_v`` – velocity deviation variance per pixel (px² in the level's pixels).
* ``lambda_p`` – prior variance of the coarsest level's flow (px² in its pixels), Λp = λp·I.
* ``lambda_0`` – process noise of the scale evolution Eq. 3.8, Λ0 = λ0·I (px² in the finer level's
  pixels): how far the fine flow may depart from the expanded coarse flow (a scale-invariant,
  "fractal" model: the same value in every level's own pixels).
* ``window`` / ``sigma`` – the summation window (tent = two box passes, box or Gaussian; ``sigma``
  its standard deviation, px at every level).  Weights peak at 1: a window holds ``1/peak``
  constraints (``2πσ²`` for the Gaussian, ``n²`` for a box or tent of side ``n``).
* ``correlation`` – neighbouring constraints share noise through the filters (and any coherent
  misfit), so a window holds fewer *independent* constraints: each level divides its information by
  the correlation area measured on its own post-update residuals (1 for independent constraints).
* ``misfit`` – a local noise scale: a window's normalised residual energy after the update relative
  to the level's median scales its constraint noise (inflated where the flow varies inside the
  window or pixels are occluded; deflated at most 3× where the fit is better than typical), so the
  covariance follows the actual error.
* ``edge`` – an **edge-aware window** (Eq. 3.5–3.6 summed with weights that fall across intensity
  edges), σr per level, finest first (the last value repeats; None: the plain ``window``).
  Summing a window's constraints with one velocity is the prior that its pixels share one motion
  (their ``n_v`` of Eq. 3.3 is small); across an object's edge they do not, and the window mixes
  the two motions — what blurs disparity edges.  The window is the recursive domain transform
  (Gastal & Oliveira 2011, ``cv2.ximgproc`` DTF_RF, two iterations) of spatial σ ``sigma`` guided
  by ``prev``'s Gaussian level on the solution grid, intensity scale σr (intensities in [0, 1]): its
  weights are positive and normalised (J stays positive semi-definite), and a window holds
  ``1/peak`` of its flat-image kernel's constraints (~170 at σ = 7 px against the tent's 289: it is
  more peaked), so the covariance stays honest.
* ``drop_outside`` – the measurement equation (Eq. 3.9) exists only where the warped position
  (Eq. 3.7) lies inside the next frame; elsewhere the warp replicates the border and the "residual"
  is spurious, so those constraints get zero weight (the prior carries the pixel).  With large
  motions a border strip as wide as the motion otherwise pulls whole coarse windows.

  Measured (``benchmarks/bench_flow.py`` / flowbench, EPE face_small / face_large / moto_small):
  plain tent windows 0.080 / 0.142 / 2.63; + ``drop_outside`` 0.078 / 0.122 / 2.57; σr = 0.5 on the
  two finest levels 0.090 / 0.141 / 2.42; the defaults (σr 0.5, 0.5, then 1.0, and
  ``drop_outside``) 0.093 / 0.145 / 1.96, with the face sets' Spearman ρ up from 0.51 / 0.60 to
  0.60 / 0.60.  Edge-aware windows on the coarse levels are what the motorcycle needs (its
  errors start there: a σ = 7 px window at 1/16 resolution spans a third of the frame) and what
  costs face_large (its large motions want the coarse levels' wide support) — dropping the
  out-of-frame constraints pays for that.  Also measured and rejected: a heavier-tailed ``n_ft``
  (Cauchy / Geman–McClure IRLS re-weighting of every pixel by its own warped residual) made the
  motorcycle worse (3.6–7 px: with one warp per level the residual is measured about the coarse
  prediction, so it down-weights exactly the pixels that carry the correction); the normalized-
  convolution transform (box-like kernel) 2.1–2.3 px; smaller coarse windows alone 2.5–2.7 px;
  an edge-aware smoothing of the output flow: no gain.
  The cost on the estimation loop's face box (256 px, ``levels=4``, synthetic face warps that
  move the background with the face): EPE 0.139 px against 0.115 with plain windows, and
  ``edge=(0.5, 0.5, None)`` (edge-aware on the two finest levels only) or ``edge=None`` give
  0.107 there — the option to pass when only faces matter.
* ``coupling`` β – how the neighbours' constraints are linearised about the window centre (1: the
  classical constant-flow window, smooth but biased where the flow varies; 0: each about its own
  estimate, unbiased but noisy).  0.2 cut the face-set EPE by a third against 1.

* ``refine`` α – an optional variational refinement of the final full-resolution flow (not in
  the thesis): OpenCV's ``VariationalRefinement`` (brightness and gradient constancy with a
  smoothness term of weight α, the refinement step of DIS flow; Brox et al. 2004), started from
  the estimate, on the (photometrically normalised) frames.  A window of σ px averages a motion
  that is local on that scale; the variational step's per-pixel data term with weak smoothness
  recovers it where the image has texture.  The covariance stays the windowed posterior's (the
  refinement has none of its own).  Off by default; the ``accurate`` tracker preset uses α = 10.
  Round trip (``accurate``, anger's inner brows, three noise/head-motion seeds): landmark RMS
  0.35 / 0.34 / 0.35 → 0.30 / 0.29 / 0.30 px; α = 5: 0.28 px but the real clip's laugh read as
  32 % less zygomatic with twice the clipped actuations; α = 20 (OpenCV's default): 0.34 px.

Speed: everything is vectorised float32 OpenCV/numpy — separable filters, box sums, closed-form 2×2
solves, ``cv2.remap``.  The ``strided`` finest levels (by default the three finest) keep all
their constraints (warp, derivatives and products at the level's resolution) but sum windows and
solve on a grid ``stride`` levels coarser (every 4th pixel by default, at most the coarsest grid):
a σ = 7 px window makes the posterior field smooth on that scale (its spectrum is ~e⁻¹⁵ at the
grid's Nyquist frequency), so sampling it there loses almost nothing and the window sums and solves
cost a sixteenth.  (On the motorcycle pair, whose disparity has sharp edges, it costs 0.15 px EPE.)
Per warp the level does the fewest full-resolution passes the method needs (profiled with
cProfile/line timing at one thread; the bicubic warp is a quarter of them and is left as §7.1 asks):

* the filters are linear, so ``2 f_s = D(a + b_w)`` and ``-2 f_t = 2P(a - b_w)``: three filterings
  of two sums instead of six of the two images (and the photometric gain/offset rides in the sums);
* Eq. 3.5's weight in two passes (``(nwin/λv)/(‖2f_s‖² + 4λft/λv)``), products by
  ``cv2.multiply``/``accumulateProduct``, each product reduced to the solution grid as soon as it
  is formed (one scratch image for all of them);
* the out-of-frame test (Eq. 3.9) only on the border strips the motion can leave by (bounded by
  the range of v on the grid: E is a convex interpolation);
* full-resolution intermediates in per-thread scratch images reused by every warp and call
  (fresh pages are zeroed on first touch; this matters most in a process whose allocator returns
  large blocks to the system, e.g. Blender's); quantiles and medians by one partial sort.

Those keep the results of the straightforward implementation (same EPE and calibration to 4
digits on flowbench) at ~0.8× its time: 0.61 / 0.61 / 0.61× DIS medium (face_small / face_large /
moto_small, ``benchmarks/bench_flow.py`` interleaved at one thread, load ~1; 0.65–0.72 in runs on
the loaded shared machine; 0.84–0.89 before).  The tracker's roi call (220×340 box of a 640×360
frame, levels=4): 0.9× DIS medium on the bare box, against 1.1× before.  Measured and rejected: fixed-point maps
(``cv2.convertMaps``: remap's float path converts to the same 1/32 px fixed point internally, no
gain), relative remap maps (4× slower), horizontal banding for cache locality (no gain), a
frozen-gradient second warp (face_large EPE 0.145 → 0.22), a smaller correlation region (EPE
creeps towards the face_large goal, no measurable gain).
With a ``roi`` only the box plus the window's half-width (plus one coarsest pixel) is processed.
"""
from __future__ import annotations

import threading

import numpy as np
import cv2

__all__ = ["estimate_flow", "bayes_posterior", "kalman_scale_update", "derivatives", "window_weights",
           "num_levels", "noise_variance", "DEFAULTS", "ROI_VARIANCE"]

#: Variance (px²) reported outside the ``roi`` box: "no information".
ROI_VARIANCE = 1.0e4
#: Smallest short side (px) of the coarsest pyramid level (DESIGN.md Flow API).
MIN_LEVEL_SIDE = 16
#: The misfit scale may also shrink the noise of windows fitting better than the median, by at most this factor.
_MISFIT_CAP = 3.0

#: Default options (see the module docstring for their meaning; chosen by ``benchmarks/bench_flow.py``).
DEFAULTS = dict(
    warps=(1, 1, 2),        # warps per level, finest first; the last value repeats for coarser levels
    window="tent",          # "gauss", "box" or "tent" (two box passes); all of std. deviation sigma
    sigma=7.0,              # px at every level (or a per-level tuple, finest first)
    deriv="5tap",           # "5tap" (Simoncelli/Farid matched pair) or "3tap" (central diff + [1 2 1]/4)
    pyramid="laplacian",    # "laplacian" (band-pass, thesis §7.1) or "gaussian"
    lambda_v=0.02,          # px²
    lambda_ft=None,         # None = 2σn² with σn measured on prev (Immerkær); else intensity² in [0,1] units
    lambda_p=4.0,           # px² at the coarsest level
    lambda_0=1.0,           # px² per level (process noise of Eq. 3.8)
    coupling=0.2,           # β: neighbours' constraints re-linearised about the centre (1) or their own v (0)
    correlation=True,       # count a window's constraints per correlation area, measured from the residuals
    misfit=True,            # inflate the constraint noise where the window's residuals exceed the median
    calibrated=1,           # this many finest levels apply `correlation` and `misfit` (coarser: λ0 dominates)
    strided=3,              # this many finest levels sum windows and solve on a coarser grid (0 = none)
    stride=2,               # ... that many levels coarser (1: every 2nd pixel, 2: every 4th)
    normalize=True,         # robust global gain/offset of next vs prev (intensity quantiles)
    edge=(0.5, 0.5, 1.0),   # edge-aware window: intensity scale σr per level, finest first (None = plain window)
    drop_outside=True,      # constraints whose warped position leaves the next frame are dropped (Eq. 3.9)
    refine=None,            # smoothness α of a variational refinement of the final flow (None = off)
)
#: Iterations (horizontal + vertical passes) of the edge-aware window's recursive domain transform.
_EDGE_ITERS = 2

# Simoncelli & Farid's 5-tap matched prefilter / derivative (optimally rotation-invariant gradients).
_P5 = np.array([0.037659, 0.249153, 0.426375, 0.249153, 0.037659], np.float32)
_D5 = np.array([0.109604, 0.276691, 0.0, -0.276691, -0.109604], np.float32)
_P3 = np.array([0.25, 0.5, 0.25], np.float32)
_D3 = np.array([0.5, 0.0, -0.5], np.float32)
# cv2.sepFilter2D correlates (no kernel flip): the derivative taps are reversed so that the result
# is +∂/∂x (correlation with [-0.5, 0, 0.5] gives (f(x+1) - f(x-1))/2).
_D5c = (_D5[::-1] / np.dot(np.arange(-2, 3), _D5[::-1])).astype(np.float32)  # unit gain on a ramp
_D3c = _D3[::-1].copy()
_BORDER = cv2.BORDER_REFLECT101


# --------------------------------------------------------------------------------------------------
# Equations 3.5 and 3.12-3.13 (per-pixel closed form; also the unit-tested reference)
# --------------------------------------------------------------------------------------------------

def _inv2(a11, a12, a22):
    """Closed-form inverse of the symmetric 2×2 matrices [[a11, a12], [a12, a22]] (element-wise)."""
    det = a11 * a22 - a12 * a12
    inv = 1.0 / det
    return a22 * inv, -a12 * inv, a11 * inv


def bayes_posterior(fx, fy, ft, lambda_v, lambda_ft, prior_cov, window=None):
    """Eq. 3.5–3.6: Gaussian posterior of the velocity given gradient measurements.

    ``fx, fy, ft`` are arrays of spatial/temporal derivatives; the constraints of the last two axes
    (or of ``window`` – a weight array of the same shape) are summed: ``J = Σ w J_i/(λv‖f_s‖²+λft)``,
    ``b = Σ w b_i/(...)``.  ``prior_cov`` is Λp (2×2).  Returns ``(v̂ (2,), Λv (2,2))``.
    """
    fx, fy, ft = (np.asarray(a, np.float64) for a in (fx, fy, ft))
    w = np.ones_like(fx) if window is None else np.asarray(window, np.float64)
    w = w / (lambda_v * (fx * fx + fy * fy) + lambda_ft)
    J = np.array([[np.sum(w * fx * fx), np.sum(w * fx * fy)], [np.sum(w * fx * fy), np.sum(w * fy * fy)]])
    b = np.array([np.sum(w * fx * ft), np.sum(w * fy * ft)])
    cov = np.linalg.inv(J + np.linalg.inv(np.asarray(prior_cov, np.float64)))
    return -cov @ b, cov


def kalman_scale_update(v_coarse, cov_coarse, fx, fy, ft_warped, lambda_v, lambda_ft, lambda_0,
                        window=None, scale=2.0):
    """Eq. 3.8–3.13: one Kalman step over scale for a single pixel (reference implementation).

    ``v_coarse``/``cov_coarse``: the coarse estimate at this pixel (already interpolated by E(l), in
    coarse-level pixels).  The prediction is ``E v̂ = scale·v`` with ``Λ' = scale² Λv + λ0 I``
    (Eq. 3.10, last line); ``ft_warped`` is the temporal derivative of the sequence warped by the
    prediction (Eq. 3.11, so ``ν = -ft``).  Update form Eq. 3.12–3.13:
    ``Λv(l+1) = [Σ J/(λv‖f_s‖²+λft) + Λ'⁻¹]⁻¹``, ``v̂(l+1) = E v̂ + Λv(l+1) Σ b'/(...)`` with
    ``b' = f_s ν``.  Returns ``(v̂ (2,), Λv (2,2))``.
    """
    fx, fy, ft = (np.asarray(a, np.float64) for a in (fx, fy, ft_warped))
    w = np.ones_like(fx) if window is None else np.asarray(window, np.float64)
    w = w / (lambda_v * (fx * fx + fy * fy) + lambda_ft)
    vp = scale * np.asarray(v_coarse, np.float64)
    Lp = scale * scale * np.asarray(cov_coarse, np.float64) + lambda_0 * np.eye(2)
    J = np.array([[np.sum(w * fx * fx), np.sum(w * fx * fy)], [np.sum(w * fx * fy), np.sum(w * fy * fy)]])
    bprime = np.array([np.sum(w * fx * -ft), np.sum(w * fy * -ft)])
    cov = np.linalg.inv(J + np.linalg.inv(Lp))
    return vp + cov @ bprime, cov


# --------------------------------------------------------------------------------------------------
# input checking
# --------------------------------------------------------------------------------------------------

def _as_unit_float(img, name):
    """The validated image as float32 in [0, 1] (uint8 scaled by 1/255)."""
    return _to_unit(_checked(img, name))


def _checked(img, name):
    """``img`` itself after the checks of DESIGN.md's Flow API (``ValueError`` otherwise)."""
    if not isinstance(img, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(img).__name__}")
    if img.ndim != 2:
        raise ValueError(f"{name} must be a 2-D grey image (H, W), got shape {img.shape}"
                         + (" (convert colour frames to grey first)" if img.ndim == 3 else ""))
    if img.size == 0:
        raise ValueError(f"{name} is empty (shape {img.shape})")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.float32:
        lo, hi = float(img.min()), float(img.max())
        if not (lo >= 0.0 and hi <= 1.0):   # also false for NaN
            raise ValueError(f"{name} is float32 but not finite in [0, 1] (min {lo}, max {hi})")
        return img
    raise ValueError(f"{name} must be uint8 or float32 in [0, 1], got dtype {img.dtype}")


def _to_unit(img):
    """A checked image (or a box of it) as float32 in [0, 1]."""
    if img.dtype == np.uint8:
        return cv2.multiply(img, 1.0 / 255.0, dtype=cv2.CV_32F)
    return img


def _check_roi(roi, w, h):
    try:
        x0, y0, x1, y1 = (int(round(float(c))) for c in roi)
    except (TypeError, ValueError):
        raise ValueError(f"roi must be (x0, y0, x1, y1), got {roi!r}") from None
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise ValueError(f"roi {tuple(roi)} has no area inside the {w}x{h} image")
    return x0, y0, x1, y1


def _options(options):
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"estimate_flow got unknown option(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    o = dict(DEFAULTS)
    o.update(options)
    if o["window"] not in ("gauss", "box", "tent"):
        raise ValueError(f"window must be 'gauss', 'box' or 'tent', got {o['window']!r}")
    if o["deriv"] not in ("5tap", "3tap"):
        raise ValueError(f"deriv must be '5tap' or '3tap', got {o['deriv']!r}")
    if o["pyramid"] not in ("gaussian", "laplacian"):
        raise ValueError(f"pyramid must be 'gaussian' or 'laplacian', got {o['pyramid']!r}")
    warps = o["warps"]
    warps = (int(warps),) if np.isscalar(warps) else tuple(int(k) for k in warps)
    if not warps or min(warps) < 1:
        raise ValueError(f"warps must be >= 1 per level, got {o['warps']!r}")
    o["warps"] = warps
    if o["stride"] not in (1, 2):
        raise ValueError(f"stride must be 1 or 2, got {o['stride']!r}")
    for k in ("strided", "calibrated"):
        if not (isinstance(o[k], (int, np.integer)) and o[k] >= 0):
            raise ValueError(f"{k} must be an integer >= 0, got {o[k]!r}")
    sig = o["sigma"]
    sig = (float(sig),) if np.isscalar(sig) else tuple(float(x) for x in sig)
    if not sig or not all(np.isfinite(x) and x > 0 for x in sig):
        raise ValueError(f"sigma must be > 0 per level, got {o['sigma']!r}")
    o["sigma"] = sig
    for k in ("lambda_v", "lambda_p", "lambda_0"):
        if not (np.isfinite(o[k]) and o[k] > 0 or (k == "lambda_v" and o[k] == 0)):
            raise ValueError(f"{k} must be a positive number, got {o[k]!r}")
    edge = o["edge"]
    edge = (edge,) if (edge is None or np.isscalar(edge)) else tuple(edge)
    number = (int, float, np.integer, np.floating)
    if not edge or not all(e is None or (isinstance(e, number) and np.isfinite(e) and e > 0) for e in edge):
        raise ValueError(f"edge must be None, a positive intensity scale or a per-level tuple of them, got {o['edge']!r}")
    o["edge"] = tuple(None if e is None else float(e) for e in edge)
    if o["lambda_ft"] is not None and not (np.isfinite(o["lambda_ft"]) and o["lambda_ft"] > 0):
        raise ValueError(f"lambda_ft must be None or a positive number, got {o['lambda_ft']!r}")
    refine = o["refine"]
    if refine is not None and not (isinstance(refine, number) and not isinstance(refine, bool)
                                   and np.isfinite(refine) and refine > 0):
        raise ValueError(f"refine must be None or a positive smoothness weight, got {refine!r}")
    o["refine"] = None if refine is None else float(refine)
    return o


def num_levels(shape, levels):
    """Levels actually used: ``levels`` lowered until the coarsest short side is >= 16 px."""
    short = min(shape)
    n = 1
    while n < levels and (short >> n) >= MIN_LEVEL_SIDE:
        n += 1
    return n


def noise_variance(img):
    """Immerkær's fast robust noise estimate σ² (grey levels in the image's units), 1996."""
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    r = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REPLICATE)[1:-1, 1:-1]
    if r.size == 0:
        return 0.0
    sigma = np.sqrt(np.pi / 2.0) / 6.0 * cv2.norm(r, cv2.NORM_L1) / r.size
    return sigma * sigma


# --------------------------------------------------------------------------------------------------
# the coarse-to-fine Kalman flow
# --------------------------------------------------------------------------------------------------

def estimate_flow(prev, next, levels=5, *, roi=None, **options):
    """Dense flow ``prev → next`` and its per-pixel covariance (thesis ch. 3, Eq. 3.3–3.13).

    ``prev``, ``next``: 2-D uint8, or float32 in [0, 1], same shape.  ``levels`` counts the full
    resolution (1 = single scale, Eq. 3.5 only) and is lowered so the coarsest level's short side is
    ≥ 16 px.  ``roi=(x0, y0, x1, y1)`` limits the work to that box (outside: flow 0, variance 1e4).
    Options (keyword arguments, defaults and meaning in :data:`DEFAULTS` and the module docstring):
    ``warps`` (int or per-level tuple, finest first), ``window`` ("tent"/"box"/"gauss"), ``sigma``
    (px, or per-level tuple), ``deriv`` ("5tap"/"3tap"), ``pyramid`` ("laplacian"/"gaussian"),
    ``lambda_v``, ``lambda_ft`` (None: measured on ``prev``), ``lambda_p``, ``lambda_0``,
    ``coupling``, ``correlation``, ``misfit``, ``calibrated``, ``strided``, ``stride``,
    ``normalize``, ``edge`` (σr of the edge-aware window, or per-level tuple; None = plain window),
    ``drop_outside``.  Unknown
    options raise ``TypeError``; bad values ``ValueError``.  With a ``roi`` only the box plus a
    margin is processed, so the cost scales with the box's area; the image noise and the
    photometric gain still come from the whole frames (cheap whole-frame statistics, so that the
    flow inside the box is that of a full-frame run).

    Returns ``flow`` (H, W, 2) float32 px with prev(x, y) ≈ next(x + u, y + v), and ``cov``
    (H, W, 3) float32 = (var_u, cov_uv, var_v) px², finite and positive-definite everywhere.
    """
    a = _checked(prev, "prev")
    b = _checked(next, "next")
    if a.shape != b.shape:
        raise ValueError(f"prev and next differ in shape: {a.shape} vs {b.shape}")
    try:
        levels = int(levels)
    except (TypeError, ValueError):
        raise ValueError(f"levels must be an integer >= 1, got {levels!r}") from None
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    o = _options(options)
    h, w = a.shape
    if roi is None:
        return _flow_full(_to_unit(a), _to_unit(b), levels, o)

    x0, y0, x1, y1 = _check_roi(roi, w, h)
    # Work on the box plus a margin, its origin aligned to the coarsest level's pixel grid so the
    # pyramid samples the same positions as a full-frame run (same flow inside the box).
    # (Aligned to the requested number of levels: the box plus margin may allow more levels than
    # the bare box, and a multiple of a larger power of two is aligned for every coarser grid.)
    step = 1 << (min(levels, num_levels((h, w), levels)) - 1)
    margin = step + _window_radius(max(o["sigma"]), o["window"])
    cx0 = max(0, (x0 - margin) // step * step)
    cy0 = max(0, (y0 - margin) // step * step)
    cx1, cy1 = min(w, x1 + margin), min(h, y1 + margin)
    # The nuisance parameters (image noise, photometric gain) are properties of the frames, measured
    # on the whole frames as a full-frame run does (so the flow inside the box is the same): the
    # noise on the central quarter, the gain on Gaussian level 3 -- ~5 % of the box's flow cost.
    a, b = _to_unit(a), _to_unit(b)
    f_c, c_c = _flow_full(a[cy0:cy1, cx0:cx1], b[cy0:cy1, cx0:cx1], levels, o, _frame_stats(a, b, o))
    flow = np.zeros((h, w, 2), np.float32)
    cov = np.empty((h, w, 3), np.float32)
    # "no information" (1e4, 0, 1e4) outside the box, written once (row copies of a template)
    row = np.tile(np.array([ROI_VARIANCE, 0.0, ROI_VARIANCE], np.float32), (w, 1))
    cov[:y0] = row
    cov[y1:] = row
    cov[y0:y1, :x0] = row[:x0]
    cov[y0:y1, x1:] = row[x1:]
    sy, sx = slice(y0 - cy0, y1 - cy0), slice(x0 - cx0, x1 - cx0)
    flow[y0:y1, x0:x1] = f_c[sy, sx]
    cov[y0:y1, x0:x1] = c_c[sy, sx]
    return flow, cov


_GRIDS = {}


def _grid(h, w):
    """Pixel-coordinate grids (x, y) of an h×w image, cached (the remap maps are grid + flow)."""
    g = _GRIDS.get((h, w))
    if g is None:
        if len(_GRIDS) > 16:
            _GRIDS.clear()
        g = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        for x in g:
            x.flags.writeable = False
        _GRIDS[(h, w)] = g
    return g


_GAINS = {}


def _noise_gain(level, band, deriv):
    """Per-pixel variance of the prefiltered level-``level`` image per unit white pixel noise.

    Measured once by running unit white noise through the same pyramid (Gaussian, or Laplacian
    band when ``band``) and the derivative prefilter: λft of a level is ``λft(pixel noise) × gain``.
    """
    key = (level, bool(band), deriv)
    if key not in _GAINS:
        n = np.random.default_rng(12345).standard_normal((512, 512)).astype(np.float32)
        g = [n]
        for _ in range(level + 1):
            g.append(cv2.pyrDown(g[-1]))
        x = g[level]
        if band:
            x = x - cv2.pyrUp(g[level + 1], dstsize=(x.shape[1], x.shape[0]))
        pk = _P5 if deriv == "5tap" else _P3
        y = cv2.sepFilter2D(x, -1, pk, pk, borderType=_BORDER)[4:-4, 4:-4]   # off the reflected border
        _GAINS[key] = float(np.mean(y * y))
    return _GAINS[key]


def _window(sig, kind):
    """Window-sum operator with standard deviation ``sig`` px and its peak-1 constraint count."""
    if kind == "gauss":
        k = 2 * int(np.ceil(2.5 * sig)) + 1     # ±2.5σ holds 98.8% of the weight

        def wsum(x):
            return cv2.GaussianBlur(x, (k, k), sig, borderType=_BORDER)
        return wsum, np.float32(2.0 * np.pi * sig * sig)
    passes = 1 if kind == "box" else 2
    n = max(3, int(round(np.sqrt(12.0 * sig * sig / passes + 1.0))) | 1)
    size = (n, n)

    def wsum(x):
        y = cv2.boxFilter(x, -1, size, borderType=_BORDER)
        return cv2.boxFilter(y, -1, size, borderType=_BORDER) if passes == 2 else y
    return wsum, np.float32(n * n)


def _window_radius(sig, kind):
    """Half-width (px) of the window of :func:`_window`: a ``roi`` box is processed with this margin
    (plus one coarsest-level pixel), so the windows of its border pixels stay inside the region."""
    if kind == "gauss":
        return int(np.ceil(2.5 * sig))
    passes = 1 if kind == "box" else 2
    n = max(3, int(round(np.sqrt(12.0 * sig * sig / passes + 1.0))) | 1)
    return passes * (n // 2)


_DT_COUNTS = {}


def _dt_count(ss):
    """Constraint count (1/peak weight) of the edge-aware window of spatial σ ``ss`` on a flat image.

    The recursive domain transform's kernel is exponential-like: more peaked than the tent of the same
    standard deviation, so it holds fewer constraints (~170 against 289 at σ = 7 px).  Counting them
    as 1/peak keeps the posterior covariance honest (Eq. 3.5: a window of n unit-weight constraints).
    """
    key = round(ss, 4)
    if key not in _DT_COUNTS:
        r = int(np.ceil(8 * ss)) + 2
        g = np.full((2 * r + 1, 2 * r + 1), 0.5, np.float32)
        x = np.zeros_like(g)
        x[r, r] = 1.0
        y = cv2.ximgproc.dtFilter(g, x, ss, 1.0, mode=cv2.ximgproc.DTF_RF, numIters=_EDGE_ITERS)
        _DT_COUNTS[key] = np.float32(1.0 / float(y[r, r]))
    return _DT_COUNTS[key]


def window_weights(sigma, kind="gauss"):
    """The 2-D summation window of :func:`estimate_flow` as explicit weights (peak ≈ 1).

    The constraint of the pixel at offset (dy, dx) from the centre counts with weight
    ``weights[r + dy, r + dx]`` in the windowed J and b (Eq. 3.5–3.6).  For tests and documentation.
    """
    wsum, nwin = _window(float(sigma), kind)
    r = 3 * int(np.ceil(3 * sigma)) + 2
    imp = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    imp[r, r] = 1.0
    k = wsum(imp) * nwin        # a symmetric kernel: its impulse response is the weights
    nz = np.argwhere(k > 0)
    lo, hi = nz.min(0), nz.max(0)
    return k[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1].astype(np.float64)


def derivatives(a, b, deriv="5tap"):
    """Spatial and temporal derivatives as :func:`estimate_flow` measures them (no warp).

    ``f_s`` is the symmetric gradient (mean of both frames' gradients), ``f_t = P*(b - a)`` with
    the derivative filter's matched prefilter ``P``.  Returns ``(fx, fy, ft)`` float32.
    """
    pk, dk = (_P5, _D5c) if deriv == "5tap" else (_P3, _D3c)
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    fx = 0.5 * (cv2.sepFilter2D(a, -1, dk, pk, borderType=_BORDER) + cv2.sepFilter2D(b, -1, dk, pk, borderType=_BORDER))
    fy = 0.5 * (cv2.sepFilter2D(a, -1, pk, dk, borderType=_BORDER) + cv2.sepFilter2D(b, -1, pk, dk, borderType=_BORDER))
    ft = cv2.sepFilter2D(b - a, -1, pk, pk, borderType=_BORDER)
    return fx, fy, ft


def _frame_stats(a, b, o, pa=None, pb=None):
    """Whole-frame nuisance parameters: λft (image noise) and the photometric gain/offset.

    Properties of the frames, not of the region the flow is computed in: with a ``roi`` they still
    come from the whole frames, so the flow inside the box is that of a full-frame run (measured:
    from the box plus margin instead, the flow there moves by up to 0.055 px — λft's Immerkær
    estimate and the quantile gain depend on the content).
    """
    h, w = a.shape
    lam_ft = o["lambda_ft"]
    if lam_ft is None:
        # Difference of two frames of the same camera: twice the first frame's noise variance; a
        # floor of 8-bit quantisation (1/12 LSB² per frame) keeps it positive on noiseless frames.
        # (Measured on the central quarter of the frame when it is large: ~10⁴ pixels suffice.)
        cy, cx = (slice(h // 4, h - h // 4), slice(w // 4, w - w // 4)) if min(h, w) >= 128 else (slice(None),) * 2
        lam_ft = 2.0 * max(noise_variance(a[cy, cx]), 1.0 / 12.0 / 255.0 ** 2)
    gain, offset = 1.0, 0.0
    if o["normalize"]:
        # Photometric nuisance (global gain/offset), fitted from the intensity distributions of
        # Gaussian level 3 (or the coarsest there is; no alignment needed); changes inside the
        # dead band are left alone.
        lf = min(3, num_levels((h, w), 4) - 1)
        if pa is None:
            pa, pb = [a], [b]
            for _ in range(lf):
                pa.append(cv2.pyrDown(pa[-1]))
                pb.append(cv2.pyrDown(pb[-1]))
        gain, offset = _compose(gain, offset, _photometric_fit(pa[lf], pb[lf]))
    return lam_ft, gain, offset


def _flow_full(a, b, levels, o, stats=None):
    h, w = a.shape
    nl = num_levels((h, w), levels)
    pa, pb = [a], [b]
    for _ in range(max(nl - 1, min(3, num_levels((h, w), 4) - 1))):
        pa.append(cv2.pyrDown(pa[-1]))
        pb.append(cv2.pyrDown(pb[-1]))
    lam_ft, gain, offset = stats if stats is not None else _frame_stats(a, b, o, pa, pb)
    del pa[nl:], pb[nl:]
    laplacian = o["pyramid"] == "laplacian"
    gauss = list(pa)                 # the Gaussian levels: guides of the edge-aware window
    if laplacian:
        # Band-pass levels (thesis §7.1): subtract the expanded next-coarser Gaussian level; the
        # coarsest level stays low-pass.
        for lv in (pa, pb):
            for l in range(nl - 1):
                hh, ww = lv[l].shape
                e = cv2.pyrUp(lv[l + 1], dst=_workspace(hh, ww, 1, tag="band-a" if lv is pa else "band-b")[0],
                              dstsize=(ww, hh))
                lv[l] = cv2.subtract(lv[l], e, dst=e)
    vx = vy = c11 = c12 = c22 = None
    warps, sigmas = o["warps"], o["sigma"]
    sgrid = None                     # index of the pyramid grid the current state lives on
    for l in range(nl - 1, -1, -1):
        # The solution grid of level l: its own, or the next-coarser one for the `strided` finest
        # levels (data at level l, window sums and solves every second pixel; see _level).
        g = min(l + o["stride"], sgrid) if (l < o["strided"] and sgrid is not None) else l
        gh, gw = pa[g].shape
        if vx is None:
            # Coarsest level: zero-mean prior N(0, Λp) (Eq. 3.5).
            vpx = np.zeros((gh, gw), np.float32)
            vpy = np.zeros((gh, gw), np.float32)
            lp = np.float32(o["lambda_p"])
            P = (lp, np.float32(0.0), lp)
        else:
            # Eq. 3.8 / 3.10: E(l) = Burt–Adelson expand (pyrUp, aligned with pyrDown's sampling)
            # when the grid changes, flow ×2 (into level-l pixels), Λ' = 4 E Λv Eᵀ + Λ0 (per-pixel
            # 2×2, the neighbours' correlations dropped as the thesis does).
            for q in range(sgrid - 1, g - 1, -1):
                size = (pa[q].shape[1], pa[q].shape[0])
                vx, vy = cv2.pyrUp(vx, dstsize=size), cv2.pyrUp(vy, dstsize=size)
                c11, c12, c22 = (cv2.pyrUp(c, dstsize=size) for c in (c11, c12, c22))
            two, four, l0 = np.float32(2.0), np.float32(4.0), np.float32(o["lambda_0"])
            vpx, vpy = vx * two, vy * two
            P = (c11 * four + l0, c12 * four, c22 * four + l0)
        photo = None
        if o["normalize"] and (gain != 1.0 or offset != 0.0):
            off = offset if (not laplacian or l == nl - 1) else 0.0   # band-pass levels have no DC
            photo = (1.0 / gain, -off / gain)        # b ≈ (b_raw - off)/gain, applied in _level
        k = warps[min(l, len(warps) - 1)]
        sg = sigmas[min(l, len(sigmas) - 1)]
        # λft of this level: the per-pixel variance of the measured (pyramid-filtered, prefiltered)
        # temporal derivative that the image noise causes.
        lam_l = lam_ft * _noise_gain(l, laplacian and l < nl - 1, o["deriv"])
        # Edge-aware window on the finest levels: guided by prev's Gaussian level on the solution grid.
        sr = o["edge"][min(l, len(o["edge"]) - 1)]
        vx, vy, c11, c12, c22 = _level(pa[l], pb[l], vpx, vpy, P, k, sg, np.float32(lam_l), o,
                                       stride=1 << (g - l), calibrate=l < o["calibrated"],
                                       guide=None if sr is None else gauss[g], edge=sr, photo=photo)
        sgrid = g
    flow, cov = cv2.merge([vx, vy]), cv2.merge([c11, c12, c22])
    for q in range(sgrid - 1, -1, -1):      # E to full resolution, both fields in one call per grid
        size = (pa[q].shape[1], pa[q].shape[0])
        flow, cov = cv2.pyrUp(flow, dstsize=size), cv2.pyrUp(cov, dstsize=size)
    if o["refine"] is not None:
        b_n = b if not o["normalize"] or (gain == 1.0 and offset == 0.0) else (b - offset) / gain
        flow = variational_refinement(a, b_n, flow, o["refine"])
    return flow, cov


def variational_refinement(a, b, flow, alpha):
    """``flow`` (a → b) refined by OpenCV's ``VariationalRefinement`` with smoothness weight ``alpha``.

    The ``refine`` option of :func:`estimate_flow` (see the module docstring); ``a``, ``b`` float32
    in [0, 1] (8-bit inside OpenCV's refinement), ``flow`` (H, W, 2) float32 px.  Returns a new array.
    """
    def to_u8(img):      # rounded and saturated
        return img if img.dtype == np.uint8 else cv2.convertScaleAbs(img, alpha=255.0)
    refined = np.ascontiguousarray(flow, dtype=np.float32).copy()
    vr = cv2.VariationalRefinement_create()
    vr.setAlpha(float(alpha))
    vr.calc(to_u8(a), to_u8(b), refined)
    return refined


#: Photometric changes smaller than this (|gain - 1|, |offset|) are left alone: they are within the
#: error of the robust fit itself when content moves, and correcting them costs accuracy on
#: low-texture regions (0.3 grey levels move a flat cheek by a tenth of a pixel).
PHOTOMETRIC_DEADBAND = (0.005, 0.5 / 255.0)


def _compose(gain, offset, fit):
    """Compose a residual fit ``b_corrected ≈ g·a + o`` with the correction already applied."""
    if fit is None:
        return gain, offset
    g2, o2 = fit
    if abs(g2 - 1.0) < PHOTOMETRIC_DEADBAND[0] and abs(o2) < PHOTOMETRIC_DEADBAND[1]:
        return gain, offset
    return float(np.clip(gain * g2, 0.5, 2.0)), offset + gain * o2


def _quantiles(x, qs):
    """``np.quantile(x, qs)`` (linear interpolation) by one partial sort: a tenth of its overhead."""
    x = np.asarray(x).ravel()
    n = x.size
    pos = [q * (n - 1) for q in qs]
    lo = [int(np.floor(p)) for p in pos]
    kth = sorted({k for l in lo for k in (l, min(l + 1, n - 1))})
    part = np.partition(x, kth)
    return np.array([float(part[l]) + (p - l) * (float(part[min(l + 1, n - 1)]) - float(part[l]))
                     for p, l in zip(pos, lo)])


def _median(x):
    """``np.median`` of an array by one partial sort (its overhead dominates on small arrays)."""
    x = np.asarray(x).ravel()
    n = x.size
    k = [(n - 1) // 2, n // 2]
    part = np.partition(x, k)
    return 0.5 * (float(part[k[0]]) + float(part[k[1]]))


def _photometric_fit(a, b):
    """Robust global gain/offset ``b ≈ g·a + o`` from the two frames' intensity distributions.

    Quantiles, not pixel pairs: the distribution of a frame hardly changes when its content moves,
    so the fit needs no alignment: ``g`` is the ratio of inter-quartile ranges, ``o`` matches the
    medians.  Returns None when a frame has no contrast.
    """
    qa = _quantiles(a, (0.25, 0.5, 0.75))
    qb = _quantiles(b, (0.25, 0.5, 0.75))
    ra, rb = qa[2] - qa[0], qb[2] - qb[0]
    if ra < 1e-3 or rb < 1e-3:
        return None
    g = float(rb / ra)
    return g, float(qb[1] - g * qa[1])


def _outside(mx, my, vx, vy):
    """Pixels whose warped position (``mx``, ``my``) leaves the frame, as ``[(slice, mask), ...]``.

    Only border strips as wide as the motion towards that border can leave it: the maps are the
    pixel grid plus E(v), and E's weights are positive and sum to one, so E v lies within
    [min v, max v] of the solution grid (``vx``, ``vy``).  So only the left columns can leave on
    the left (x < 0), and only if min vx < 0, and so on.  Testing those strips is the same result
    as testing every pixel, at a fraction of the cost.
    """
    h, w = mx.shape
    lox, hix = cv2.minMaxLoc(vx)[:2]
    loy, hiy = cv2.minMaxLoc(vy)[:2]
    res = []
    for lo, hi, m, n in ((lox, hix, mx, w), (loy, hiy, my, h)):
        mt = m if m is mx else m.T            # the axis of this coordinate last
        if lo < 0.0:
            k = min(n, int(np.ceil(-lo)) + 1)
            out = mt[:, :k] < 0.0
            if out.any():
                res.append(((slice(None), slice(0, k)) if m is mx else (slice(0, k), slice(None)),
                            out if m is mx else out.T))
        if hi > 0.0:
            k = min(n, int(np.ceil(hi)) + 1)
            out = mt[:, n - k:] > n - 1
            if out.any():
                res.append(((slice(None), slice(n - k, n)) if m is mx else (slice(n - k, n), slice(None)),
                            out if m is mx else out.T))
    return res


def _channels(y):
    """The channels of an (h, w, c) image as contiguous (h, w) arrays (one copy: faster than cv2.split)."""
    return np.ascontiguousarray(y.transpose(2, 0, 1))


_WORK = threading.local()
#: At most this much scratch memory is kept between calls (per thread).
_WORK_BYTES = 128 << 20


def _workspace(h, w, n, c=1, tag=""):
    """``n`` float32 h×w (×c channels) scratch images, kept per thread, shape and ``tag`` (the user)
    for the next call: intermediates only, never a returned result.  Reusing warm memory instead of
    allocating fresh images is a tenth of the run time (fresh pages are zeroed on first touch)."""
    cache = getattr(_WORK, "images", None)
    if cache is None:
        cache = _WORK.images = {}
    key = (h, w, c, tag)
    bufs = cache.get(key)
    if bufs is None or len(bufs) < n:
        if len(cache) > 32 or sum(len(v) * v[0].nbytes for v in cache.values()) > _WORK_BYTES:
            cache.clear()            # e.g. a tracker's roi changing size: do not hoard memory
        shape = (h, w) if c == 1 else (h, w, c)
        bufs = cache[key] = [np.empty(shape, np.float32) for _ in range(n)]
    return bufs


def _level(a, b, vpx, vpy, P, nwarps, sig, lam_ft, o, stride=1, calibrate=True, guide=None, edge=None,
           photo=None):
    """Iterated Kalman update (Eq. 3.11–3.13) at one pyramid level.

    ``a``, ``b``: the level's images; ``vpx, vpy, P``: the prediction E v̂ and Λ' (Eq. 3.10) on the
    solution grid, which is the level's own grid (``stride=1``) or a coarser pyramid grid
    (``stride`` = 2 or 4): every constraint of the level is still used (warp, derivatives and
    products at the level's resolution), but the window sums and the 2×2 solves run on the coarser
    grid, where the σ ≈ 7 px posterior field is still finely sampled.
    Flows are in the level's pixels.  Returns ``(vx, vy, c11, c12, c22)`` on the solution grid.

    ``guide``: an image on the solution grid (prev's Gaussian level there) or None.  With a guide the
    window is edge-aware (Eq. 3.5–3.6 with weights that fall across intensity edges, see the module
    docstring): a recursive domain transform of spatial σ ``sig`` (level pixels) and intensity scale
    ``edge``; its constraint count is ``1/peak`` of its flat-image kernel.  With
    ``o["drop_outside"]`` the constraints of pixels warped outside ``b`` get zero weight.

    The symmetric gradient ``f_s = (∇a + ∇b_w)/2`` and ``f_t = b_w - a`` are carried doubled
    (``2 f_s``, ``2 f_t``) to save operations; the weight is rescaled so the posterior is unchanged.
    ``photo = (1/gain, -offset/gain)`` corrects ``b`` photometrically (applied after the warp).
    The level's full-resolution intermediates live in per-thread scratch images (:func:`_workspace`);
    everything returned is freshly allocated.
    """
    h, w = a.shape
    pk, dk = (_P5, _D5c) if o["deriv"] == "5tap" else (_P3, _D3c)
    pk2 = pk * np.float32(2.0)
    lam_v = float(o["lambda_v"])
    _, nwin = _window(sig, o["window"])            # constraint count of the full-resolution window
    if stride == 1:
        wsum, _ = _window(sig, o["window"])
        down = None
        up = None
    else:
        wsum_grid, _ = _window(sig / stride, o["window"])
        sizes = [(w, h)]
        while len(sizes) < stride.bit_length():
            sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))

        def down(x):   # products sampled on the solution grid (Burt–Adelson reduce, what E expands)
            for sz in sizes[1:]:
                x = cv2.pyrDown(x, dstsize=sz)
            return x

        def up(x, dst=None):     # E: solution grid -> the level's resolution
            for sz in sizes[-2:0:-1]:
                x = cv2.pyrUp(x, dstsize=sz)
            return cv2.pyrUp(x, dst=dst, dstsize=sizes[0])

    dtf = None
    if guide is not None:
        # Edge-aware window: the domain transform's weights are positive and normalised, so the
        # windowed J stays a positive combination of the pixels' J_i (positive semi-definite).
        # Built once per level (the guide's domain transform), applied to every warp's products.
        dtf = cv2.ximgproc.createDTFilter(guide, float(sig / stride), float(edge),
                                          mode=cv2.ximgproc.DTF_RF, numIters=_EDGE_ITERS)
        # flat-image constraint count of this window (in the level's pixels: a grid pixel stands
        # for stride² of them, as the tent's count above)
        nwin = _dt_count(float(sig / stride)) * np.float32(stride * stride)

    def wsum_many(xs):
        # one multi-channel window pass instead of one per product (xs already on the grid)
        if dtf is not None:      # the domain transform takes at most 4 channels per call
            out = []
            gh, gw = xs[0].shape
            for i in range(0, len(xs), 4):
                chunk = xs[i:i + 4]
                if len(chunk) == 1:
                    out.append(dtf.filter(chunk[0]))
                else:      # (into a scratch image: the channels are copied out below)
                    y = dtf.filter(cv2.merge(chunk), _workspace(gh, gw, 1, len(chunk))[0])
                    out += list(_channels(y))
            return out
        return list(_channels((wsum if down is None else wsum_grid)(cv2.merge(xs))))
    # Prior information Λ'^-1 and Λ'^-1·E v̂ (closed-form 2×2 inverse), fixed over the warps.
    q11, q12, q22 = _inv2(*P)
    qv1 = q11 * vpx + q12 * vpy
    qv2 = q12 * vpx + q22 * vpy
    gx, gy = _grid(h, w)
    vx, vy = vpx, vpy
    beta = np.float32(o["coupling"])
    # Photometric correction of the next frame, b ≈ (b_raw - offset)/gain, applied after the warp
    # (the bicubic weights sum to one, so warping commutes with it) inside the sums below: free.
    ig, io = (1.0, 0.0) if photo is None else photo
    # Eq. 3.5's weight nwin/(λv‖2f_s‖² + 4λft) as (nwin/λv)/(‖2f_s‖² + 4λft/λv): one operation less.
    if lam_v > 0:
        wnum, wadd = np.float32(nwin / lam_v), np.float32(4.0 * float(lam_ft) / lam_v)

    def solve(j11, j12, j22, m1, m2):
        # Eq. 3.12: posterior information = data information + prior information Λ'^-1;
        # Eq. 3.13 (information form): v = Λv (Λ'^-1 E v̂ + m), closed-form 2×2 inverse.
        i11, i12, i22 = j11 + q11, j12 + q12, j22 + q22
        inv = np.float32(1.0) / (i11 * i22 - i12 * i12)
        r1, r2 = m1 + qv1, m2 + qv2
        # (the covariance Λv = [[i22, -i12], [-i12, i11]]·inv is formed only for the returned solve)
        return (i22 * r1 - i12 * r2) * inv, (i11 * r2 - i12 * r1) * inv, (i11, i12, i22, inv)

    # Full-resolution scratch images of this level, reused by every warp (and every call: see
    # _workspace): fewer large allocations and a smaller working set.
    W = _workspace(h, w, 10)
    # (and the half-resolution one of a two-step reduce)
    half = None if (down is None or len(sizes) < 3) else _workspace(sizes[1][1], sizes[1][0], 1)[0]
    for it in range(nwarps):
        fvx, fvy = (vx, vy) if up is None else (up(vx, W[8]), up(vy, W[9]))
        # Eq. 3.7 / 3.11: warp the next frame back by the current estimate (bicubic, §7.1).
        mx, my = cv2.add(gx, fvx, dst=W[0]), cv2.add(gy, fvy, dst=W[1])
        bw = cv2.remap(b, mx, my, cv2.INTER_CUBIC, dst=W[2], borderMode=cv2.BORDER_REPLICATE)
        # Eq. 3.9: a pixel warped outside the next frame has no measured f_t (the warp only
        # replicates the border), so it contributes no constraint (weight 0, below) instead of a
        # spurious one.
        outside = _outside(mx, my, vx, vy) if o["drop_outside"] else ()
        # Symmetric gradient and temporal derivative from two images instead of four filterings:
        # the filters are linear, so 2 f_s = D(a + b_w) and -2 f_t = 2P(a - b_w).
        s = cv2.addWeighted(a, 1.0, bw, ig, io, dst=W[0])
        fx = cv2.sepFilter2D(s, -1, dk, pk, dst=W[3], borderType=_BORDER)        # 2 f_x
        fy = cv2.sepFilter2D(s, -1, pk, dk, dst=W[4], borderType=_BORDER)        # 2 f_y
        s = cv2.addWeighted(a, 1.0, bw, -ig, -io, dst=W[1])
        nft = cv2.sepFilter2D(s, -1, pk2, pk, dst=W[5], borderType=_BORDER)      # -2 f_t (prefiltered)
        # Eq. 3.5: per-pixel weight 1/(λv‖f_s‖² + λft) (here with doubled f_s, f_t).
        wg = cv2.multiply(fx, fx, dst=W[0])
        cv2.accumulateProduct(fy, fy, wg)
        if lam_v > 0:
            np.add(wg, wadd, out=wg)
            np.divide(wnum, wg, out=wg)
        else:
            wg[...] = np.float32(nwin / (4.0 * float(lam_ft)))
        for sl, out in outside:
            wg[sl][out] = 0.0
        wx = cv2.multiply(wg, fx, dst=W[1])
        wy = cv2.multiply(wg, fy, dst=W[2])
        # Eq. 3.6 windowed: J = Σ w f_s f_sᵀ.  Each pixel i was warped with its own v_i; its
        # constraint about the centre's velocity v is ft_i + f_s,i·(v - v_i).  Linearising the
        # neighbours fully about the centre (β = 1) is the constant-flow window: smooth but biased
        # where the flow varies; about their own v_i (β = 0) is unbiased but leaves high-frequency
        # errors undamped.  β blends: data term J v - m, m = Σ w f_s (β f_s·v_i - ft_i) + (1-β) J v.
        # (strided levels: E v is dead after this, so g takes its image and E v_y's is the products'
        # scratch below -- two images fewer to touch per warp; unstrided: fvx is the state itself)
        g = cv2.multiply(fx, fvx, dst=W[6] if up is None else fvx)
        cv2.accumulateProduct(fy, fvy, g)
        g = cv2.scaleAdd(g, float(beta), nft, dst=g)    # β f_s·v_i - f_t
        last = it == nwarps - 1
        pairs = [(wx, fx), (wx, fy), (wy, fy), (wx, g), (wy, g)]
        if last and calibrate and o["misfit"]:
            pairs.append((nft, nft))   # windowed Σ w ft² for the residual energy after the update (below)
        if down is None:
            prods = [cv2.multiply(p, q) for p, q in pairs]
            if len(pairs) > 5:
                np.multiply(prods[5], wg, out=prods[5])
        else:
            # each product straight down to the solution grid through one scratch image
            prods = []
            for i, (p, q) in enumerate(pairs):
                x = cv2.multiply(p, q, dst=fvy)
                if i == 5:
                    np.multiply(x, wg, out=x)
                x = cv2.pyrDown(x, dst=half, dstsize=sizes[1])
                for sz in sizes[2:]:
                    x = cv2.pyrDown(x, dstsize=sz)
                prods.append(x)
        sums = wsum_many(prods)
        j11, j12, j22, m1, m2 = sums[:5]
        jv1 = j11 * vx
        jv1 += j12 * vy
        jv2 = j12 * vx
        jv2 += j22 * vy
        if len(sums) > 5:
            # Σ w f_s·(-ft) = m - β Σ w J_i v_i ≈ m - β J v (the flow is smooth over a window)
            stt = sums[5]
            sfx = m1 - beta * jv1
            sfy = m2 - beta * jv2
        if beta != 1.0:
            m1 += (1.0 - beta) * jv1
            m2 += (1.0 - beta) * jv2
        v0x, v0y = vx, vy
        vx, vy, cov = solve(j11, j12, j22, m1, m2)
    sc = None
    if calibrate and o["correlation"]:
        # Neighbouring constraints are not independent (the derivative and pyramid filters, and
        # any coherent misfit, correlate them): count the window's constraints in units of their
        # correlation area, measured from the data as the variance a window-sized box average
        # keeps of the per-pixel b-terms w·f_s·r, r = ft + f_s·δv the residual after the update
        # (linearised; 1 for independent constraints).  Measured on the central quarter of the
        # level (the statistic needs ~10⁴ pixels, not all of them).
        gh, gw = vx.shape
        y0, y1, x0, x1 = gh // 4, max(gh // 4 + 2, (3 * gh) // 4), gw // 4, max(gw // 4 + 2, (3 * gw) // 4)
        ddx, ddy = vx[y0:y1, x0:x1] - v0x[y0:y1, x0:x1], vy[y0:y1, x0:x1] - v0y[y0:y1, x0:x1]
        if up is not None:          # E is linear: E v_new - E v_old = E(v_new - v_old)
            for k in range(stride.bit_length() - 1, 0, -1):
                y0, x0 = 2 * y0, 2 * x0
                size = (2 * ddx.shape[1], 2 * ddx.shape[0])
                dst = _workspace(size[1], size[0], 2, tag="corr") if k == 1 else (None, None)
                ddx, ddy = cv2.pyrUp(ddx, dst=dst[0], dstsize=size), cv2.pyrUp(ddy, dst=dst[1], dstsize=size)
            ch, cw = min(h - y0, ddx.shape[0]), min(w - x0, ddx.shape[1])
            ddx, ddy = ddx[:ch, :cw], ddy[:ch, :cw]
            cy, cx = slice(y0, y0 + ch), slice(x0, x0 + cw)
        else:
            cy, cx = slice(y0, y1), slice(x0, x1)
        R = _workspace(ddx.shape[0], ddx.shape[1], 2, tag="corr-r")
        r = cv2.multiply(fx[cy, cx], ddx, dst=R[0])
        cv2.accumulateProduct(fy[cy, cx], ddy, r)
        r = cv2.subtract(r, nft[cy, cx], dst=r)
        u = cv2.multiply(wx[cy, cx], r, dst=R[1])
        nb = max(3, int(round(np.sqrt(12.0) * sig)) | 1)
        vu = float(cv2.meanStdDev(u)[1][0, 0]) ** 2
        if vu > 0 and min(u.shape) > nb:
            vub = float(cv2.meanStdDev(cv2.boxFilter(u, -1, (nb, nb), dst=R[0], borderType=_BORDER))[1][0, 0]) ** 2
            sc = np.float32(1.0 / float(np.clip(vub * nb * nb / vu, 1.0, nb * nb)))
    if calibrate and o["misfit"]:
        # Local model misfit: the window's normalised residual energy after the update,
        # Σ w (ft + f_s·δ)² = Σ w ft² + 2 δ·Σ w f_s ft + δᵀ J δ (δ = this update at the centre),
        # relative to its median over the level.  Where the window's constraints fit worse than
        # typical (flow varying inside the window, occlusion, specular change) their noise is
        # inflated by that factor (larger covariance, more weight to the prior); windows fitting
        # better than the median get at most _MISFIT_CAP times less noise.
        dx, dy = vx - v0x, vy - v0y         # (sfx, sfy hold Σ w f_s·(-f_t): signs below)
        chi = stt - 2.0 * (dx * sfx + dy * sfy) + dx * (j11 * dx + j12 * dy) + dy * (j12 * dx + j22 * dy)
        med = _median(chi[::4, ::4])
        if med > 0:
            mf = np.minimum(np.float32(med) / np.maximum(chi, np.float32(1e-30)), np.float32(_MISFIT_CAP))
            sc = mf if sc is None else mf * sc
    if sc is not None:
        vx, vy, cov = solve(j11 * sc, j12 * sc, j22 * sc, m1 * sc, m2 * sc)
    i11, i12, i22, inv = cov
    return vx, vy, i22 * inv, -i12 * inv, i11 * inv
