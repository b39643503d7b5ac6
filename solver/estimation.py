"""Estimation and control (thesis §5.4, Figure 5-11): muscle actuations from image motion.

Three loops in a reduced state (a full 3n-dimensional filter is too large, DESIGN.md):

* **State** ``X = [q, q̇]`` (2k): coordinates of an M-orthonormal reduced basis Ψ (``u = Ψ q``, mm):
  the first FEM modes (Eq. 6.4) *augmented with the 36 static muscle responses* ``U = K⁻¹P`` and
  re-diagonalised by Rayleigh–Ritz (the "mode-acceleration"/static-correction basis of structural
  dynamics).  Ritz vectors stay K- and M-orthogonal, so the dynamics stay diagonal, and because the
  span holds ``U`` exactly, the reduced static response of any actuation equals the full one.
* **(b) dynamics** — Eq. 4.1 projected: ``q̈ + 2ζΩ q̇ + Ω² q = Ψᵀ P a`` i.e. ``Ẋ = A X + B a``
  (Eq. 5.4) with ``A = [[0, I], [−Ω², −2ζΩ]]``, ``B = [[0], [ΨᵀP]]``; discretised with a zero-order
  hold at the video's frame interval (``expm`` of the augmented matrix ``[[A, B], [0, 0]]·Δt``).
* **(a) estimation/correction** — a Kalman filter (Eq. 5.6–5.8, discrete) whose measurement is the
  tracked 2-D (x, y) vertex displacement in mm, ``Y = C X`` with ``C`` the x/y rows of Ψ on the
  measured vertices (velocities not measured, D = 0, Eq. 5.5), and whose measurement covariance is
  each frame's ``Λm(t) = 𝓜 Λv(t)`` (§5.4).  Because Λm changes every frame the covariance update runs
  every frame, in information form: ``J = Cᵀ Λm⁻¹ C`` (block-diagonal 2×2 Λm, O(k²m)) and a Woodbury
  update of the state covariance in O(k³).  Process noise enters through the muscles (``Bd Σa Bdᵀ``,
  unknown changes of actuation) plus a small isotropic term for motion outside the muscles' span.
* **(c) optimal regulator** — Eq. 5.10–5.12 in discrete time: the *synthesis* model ``Xm`` (same
  dynamics) is driven by the 36 actuations ``a = a_ff − 𝒢 (Xm − X_ref)`` so that it tracks the
  Kalman estimate; ``𝒢 = (R + BdᵀPcBd)⁻¹BdᵀPcAd`` from the steady-state Riccati equation
  (``scipy.linalg.solve_discrete_are``, solved off-line and cached, frame interval in the key).
  ``Q`` is the tracking error's energy (strain ``Ω²`` on q, kinetic ``I`` on q̇), ``R = ρ SᵀΩ²S``
  the static strain energy of an actuation.  The feed-forward ``a_ff`` is the bounded (−0.1 ≤ a ≤ 1.5)
  actuation whose static response best matches the estimate's visible (x, y) displacement under a
  sparsity prior scaled by the estimate's own unexplained motion (``ModalEstimator.feedforward``),
  so a constant estimate equal to the static response of ``a*`` yields ``a*`` (acceptance test).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .actuators import ACTUATION_RANGE, LANDMARK_NAMES, N_ACTUATORS
from .cache import cached, content_hash

CODE_VERSION = "estimation-1"


class EstimationError(ValueError):
    """Bad input to the estimator (shapes, frame rate, images)."""


# ------------------------------------------------------------------------------------------------
# Reduced model
# ------------------------------------------------------------------------------------------------
@dataclass
class ReducedModel:
    """Diagonal reduced dynamics ``q̈ + d ⊙ q̇ + ω² ⊙ q = Bq a`` with ``u = Phi q`` (mm).

    Attributes
    ----------
    Phi : (3n, k) M-orthonormal basis (zero on fixed DOFs).
    omega2 : (k,) Ω² (rad²/s²).      damping : (k,) 2ζω per mode (1/s).
    Bq : (k, 36) modal force ``Φᵀ P``.   U : (3n, 36) static responses (shape keys).
    to_modes : (k_out, k) map from ``q`` to the physics' own eigen-coordinates (reported "modal").
    """

    Phi: np.ndarray
    omega2: np.ndarray
    damping: np.ndarray
    Bq: np.ndarray
    U: np.ndarray
    to_modes: np.ndarray | None = None

    def __post_init__(self):
        k = self.Phi.shape[1]
        if self.omega2.shape != (k,) or self.damping.shape != (k,) or self.Bq.shape[0] != k:
            raise EstimationError(f"reduced model shapes disagree: Phi {self.Phi.shape}, omega2 "
                                  f"{self.omega2.shape}, damping {self.damping.shape}, Bq {self.Bq.shape}")
        if np.any(self.omega2 <= 0):
            raise EstimationError("reduced model needs positive eigenvalues Ω² (fixed nodes missing?)")
        if self.to_modes is None:
            self.to_modes = np.eye(k)

    @property
    def k(self) -> int:
        return self.Phi.shape[1]

    @property
    def S(self) -> np.ndarray:
        """(k, 36) static map ``q = Ω⁻² Φᵀ P a`` (Eq. 4.1 with q̈ = q̇ = 0)."""
        return self.Bq / self.omega2[:, None]

    def hash(self) -> str:
        return content_hash(CODE_VERSION, self.Phi, self.omega2, self.damping, self.Bq)


def reduced_model(physics, *, n_modes: int = 40, augment_static: bool = True) -> ReducedModel:
    """Reduced basis from a ``FacePhysics``-like object (K, M, D, free, P, U, modes, omega2, …).

    The first ``n_modes`` eigenmodes (Eq. 6.4) plus, with ``augment_static``, the 36 static muscle
    responses ``U``, M-orthonormalised and re-diagonalised by Rayleigh–Ritz on the free DOFs:
    ``(ΨᵀKΨ) z = λ (ΨᵀMΨ) z``.  The result is cached (solver.cache) by the physics' content.
    """
    Phi_all = np.asarray(physics.modes, dtype=np.float64)
    n_modes = int(min(n_modes, Phi_all.shape[1]))
    P = np.asarray(physics.P, dtype=np.float64)
    U = np.asarray(physics.U, dtype=np.float64)
    free = np.asarray(physics.free)
    M = sp.csr_matrix(physics.M)
    K = sp.csr_matrix(physics.K)
    D = sp.csr_matrix(physics.D) if getattr(physics, "D", None) is not None else None
    key = content_hash(CODE_VERSION, "reduced", n_modes, augment_static, Phi_all[:, :n_modes], U,
                       P, np.asarray(physics.omega2)[:n_modes], M.data, K.data)

    def build():
        Mf, Kf = M[free][:, free], K[free][:, free]
        basis = Phi_all[free, :n_modes]
        if augment_static:
            basis = np.hstack([basis, U[free]])
        # M-orthonormalise (Cholesky of the Gram matrix, dropping near-dependent static vectors).
        G = basis.T @ (Mf @ basis)
        w, V = np.linalg.eigh(0.5 * (G + G.T))
        keep = w > 1e-10 * w.max()
        T = V[:, keep] / np.sqrt(w[keep])
        B = basis @ T
        Kr = B.T @ (Kf @ B)
        lam, Z = np.linalg.eigh(0.5 * (Kr + Kr.T))
        Psi_f = B @ Z
        Psi = np.zeros((P.shape[0], Psi_f.shape[1]))
        Psi[free] = Psi_f
        if D is not None:
            Dr = Psi_f.T @ (D[free][:, free] @ Psi_f)
            damping = np.maximum(np.diag(Dr), 0.0)
        else:  # fall back on the physics' modal damping ratio of the nearest eigenmode
            om = np.sqrt(np.asarray(physics.omega2)[:n_modes])
            zeta = np.asarray(physics.modal_damping)[:n_modes] / (2 * om)
            damping = 2 * np.interp(np.sqrt(lam), om, zeta) * np.sqrt(lam)
        to_modes = Phi_all.T @ (M @ Psi)
        return {"Phi": Psi, "omega2": lam, "damping": damping, "to_modes": to_modes}

    arr = cached("reduced", key, build)
    Psi = arr["Phi"]
    return ReducedModel(Phi=Psi, omega2=arr["omega2"], damping=arr["damping"], Bq=Psi.T @ P, U=U,
                        to_modes=arr["to_modes"])


# ------------------------------------------------------------------------------------------------
# (b) dynamics: zero-order hold
# ------------------------------------------------------------------------------------------------
def continuous_system(model: ReducedModel) -> tuple[np.ndarray, np.ndarray]:
    """``A, B`` of Eq. 5.4 for the state ``X = [q, q̇]``."""
    k = model.k
    A = np.zeros((2 * k, 2 * k))
    A[:k, k:] = np.eye(k)
    A[k:, :k] = -np.diag(model.omega2)
    A[k:, k:] = -np.diag(model.damping)
    B = np.zeros((2 * k, model.Bq.shape[1]))
    B[k:] = model.Bq
    return A, B


def discretize_zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold: ``expm([[A, B], [0, 0]] Δt) = [[Ad, Bd], [0, I]]``."""
    if not (np.isfinite(dt) and dt > 0):
        raise EstimationError(f"frame interval must be a positive number of seconds, got {dt!r}")
    n, m = B.shape
    Maug = np.zeros((n + m, n + m))
    Maug[:n, :n] = A * dt
    Maug[:n, n:] = B * dt
    E = sla.expm(Maug)
    return E[:n, :n], E[:n, n:]


# ------------------------------------------------------------------------------------------------
# (c) optimal regulator
# ------------------------------------------------------------------------------------------------
def regulator_weights(model: ReducedModel, *, rho: float = 0.02, velocity_weight: float = 1.0):
    """``Q`` (tracking-error energy) and ``R`` (static strain energy of an actuation) of Eq. 5.10."""
    k = model.k
    Q = np.zeros((2 * k, 2 * k))
    Q[:k, :k] = np.diag(model.omega2)            # strain energy ½ qᵀΩ²q (M-orthonormal basis)
    Q[k:, k:] = velocity_weight * np.eye(k)      # kinetic energy ½ q̇ᵀq̇
    S = model.S
    R = rho * (S.T @ (model.omega2[:, None] * S))
    R = 0.5 * (R + R.T) + 1e-9 * np.trace(R) / len(R) * np.eye(len(R))
    return Q, R


def lqr_gain(model: ReducedModel, dt: float, *, rho: float = 0.02, velocity_weight: float = 1.0,
             use_cache: bool = True) -> tuple[np.ndarray, bool]:
    """Steady-state discrete LQR gain 𝒢 (Eq. 5.11–5.12 with Ṗc = 0), cached by model and Δt.

    Returns ``(G, from_cache)`` with ``G`` (36, 2k): ``δa = −G δX``.
    """
    A, B = continuous_system(model)
    Ad, Bd = discretize_zoh(A, B, dt)
    Q, R = regulator_weights(model, rho=rho, velocity_weight=velocity_weight)
    key = content_hash(CODE_VERSION, "lqr", model.hash(), float(dt), float(rho), float(velocity_weight))
    hit = {"v": True}

    def build():
        hit["v"] = False
        # Scale the problem so the Riccati solver sees O(1) numbers (Ω² spans many decades).
        s = np.sqrt(np.concatenate([model.omega2, np.ones(model.k)]))
        Ts = np.diag(s)                       # z = Ts X  →  z' = Ts Ad Ts⁻¹ z + Ts Bd a
        Ad_s = (Ad * s[:, None]) / s[None, :]
        Bd_s = Bd * s[:, None]
        Q_s = Q / np.outer(s, s)
        Pc_s = sla.solve_discrete_are(Ad_s, Bd_s, Q_s, R)
        G_s = np.linalg.solve(R + Bd_s.T @ Pc_s @ Bd_s, Bd_s.T @ Pc_s @ Ad_s)
        G = G_s @ Ts
        Pc = Ts @ Pc_s @ Ts
        return {"G": G, "Pc": Pc}

    if not use_cache:
        return build()["G"], False
    arr = cached("lqr", key, build)
    return arr["G"], hit["v"]


# ------------------------------------------------------------------------------------------------
# The three loops on a generic reduced model
# ------------------------------------------------------------------------------------------------
@dataclass
class EstimatorOptions:
    actuation_sigma: float = 0.15      # per-frame s.d. of unknown actuation change (process noise)
    residual_sigma_mm: float = 0.05    # per-frame s.d. of motion outside the muscles' span (mm RMS)
    rho: float = 0.02                  # control weight R = ρ SᵀΩ²S
    ridge: float = 1e-6                # relative ridge of the feed-forward least squares
    hold_leak: float = 0.0             # per-frame shrink of the held estimate when no measurement
    # Bounds of the feed-forward least squares: muscles pull, they do not push, and the working
    # range's top.  The lower bound is a little below 0 because the placement frame is neutral, not
    # slack: a muscle can relax below its resting tone (DESIGN.md's working range reaches −0.5),
    # under the same sparsity prior as a contraction (ModalEstimator.feedforward, "Relaxation").
    # Without a lower bound, 2-D-indistinguishable muscles trade off with opposite signs
    # (crosstalk).  ``None`` = unconstrained.
    feedforward_bounds: tuple | None = (-0.1, 1.5)
    # Sparsity prior of the feed-forward (ModalEstimator.feedforward): most of the 36 muscles are
    # at rest in any expression, so a muscle is recruited only when the visible motion it would
    # explain stands out of the estimate's noise level σ̂.  Threshold λ_i = z σ̂ w_i; z = 0: off.
    # z = 20 measured on the round trip (benchmarks/bench_roundtrip.py; z 15-30 tried).
    sparsity: float = 20.0
    sparsity_eps: float = 0.2          # actuation scale ε of the log prior Σ log(a_i + ε)
    # w_i: "response" = ‖visible static response of muscle i‖ (a threshold on the motion it
    # explains); "actuation" = uniform (an exponential prior on a_i itself).
    sparsity_weighting: str = "response"
    # Parts of one anatomical muscle (names without the side suffix; each side its own muscle) that
    # share part of their prior: the log prior becomes the mixture
    # (1 − s) Σ_i log(a_i + ε) + s Σ_i log(A_m(i) + ε), A_m the total actuation of part i's muscle,
    # so a part of an already active muscle needs less evidence to be recruited (ModalEstimator.
    # feedforward, "Parts of one muscle").  () = every actuator its own prior; s = share.
    sparsity_groups: tuple = ()
    sparsity_group_share: float = 0.5


def box_least_squares(N: np.ndarray, b: np.ndarray, lo, hi, x0=None,
                      iterations: int = 8) -> np.ndarray:
    """``argmin ½ aᵀNa − bᵀa`` subject to ``lo ≤ a ≤ hi`` (N symmetric positive definite;
    ``lo``, ``hi`` scalars or one bound per variable).

    The lower bound is exact: with ``N = RᵀR`` (Cholesky) the problem is the non-negative least
    squares ``min ‖R(a − lo) − c‖`` with ``Rᵀc = b − N lo``, solved by Lawson–Hanson
    (``scipy.optimize.nnls``).  Variables above ``hi`` are then fixed at ``hi`` and the rest re-solved
    (a few passes; the upper bound is rarely active in the working range).

    ``x0`` (optional, e.g. the previous frame's solution) seeds a few active-set passes (Cholesky
    solves on the free variables); their result is returned only if it satisfies the KKT conditions
    (free variables inside the box, gradient ≥ 0 at ``lo`` and ≤ 0 at ``hi``), i.e. it is the same
    unique minimiser, else the Lawson–Hanson path above runs.  Consecutive frames rarely change
    the active set much.
    """
    from scipy.optimize import nnls
    n = len(b)
    lo = np.broadcast_to(np.asarray(lo, dtype=np.float64), (n,))
    hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), (n,))
    if x0 is not None:
        a = _box_warm_start(N, b, lo, hi, np.asarray(x0, dtype=np.float64))
        if a is not None:
            return a
    a = lo.copy()
    upper = np.zeros(n, bool)
    for _ in range(max(1, iterations)):
        free = ~upper
        Nf = N[np.ix_(free, free)]
        rhs = b[free] - N[np.ix_(free, ~free)] @ hi[~free] - Nf @ lo[free]
        R = np.linalg.cholesky(Nf).T
        c = sla.solve_triangular(R, rhs, trans="T")
        z, _ = nnls(R, c, maxiter=50 * n)
        a = hi.copy()
        a[free] = lo[free] + z
        over = free & (a > hi)
        grad = N @ np.clip(a, lo, hi) - b
        release = upper & (grad > 1e-12 * max(1.0, np.abs(b).max()))   # wants to go below hi
        if not over.any() and not release.any():
            break
        upper = (upper & ~release) | over
    return np.clip(a, lo, hi)


def _box_warm_start(N, b, lo, hi, x0, passes: int = 4):
    """:func:`box_least_squares` by active-set updates from ``x0``'s active set (a few passes), or
    None.  A result is returned only when it satisfies the KKT conditions, so it is the minimiser."""
    span = hi - lo
    at_lo = x0 <= lo + 1e-9 * span
    at_hi = ~at_lo & (x0 >= hi - 1e-9 * span)
    tol = 1e-10 * max(1.0, float(np.abs(b).max()))
    for _ in range(passes):
        free = ~(at_lo | at_hi)
        a = np.where(at_hi, hi, lo).astype(np.float64)
        if free.any():
            rhs = b[free] - N[np.ix_(free, ~free)] @ a[~free]
            try:
                L = np.linalg.cholesky(N[np.ix_(free, free)])
            except np.linalg.LinAlgError:
                return None
            a[free] = sla.cho_solve((L, True), rhs)
        g = N @ a - b
        below, above = free & (a < lo), free & (a > hi)
        release = (at_lo & (g < -tol)) | (at_hi & (g > tol))
        if not (below.any() or above.any() or release.any()):
            return a
        at_lo = (at_lo & ~release) | below
        at_hi = (at_hi & ~release) | above
    return None


def _syrk(A: np.ndarray) -> np.ndarray:
    """Upper triangle of ``AᵀA`` (BLAS dsyrk on the Fortran view of ``Aᵀ``)."""
    from scipy.linalg.blas import dsyrk
    return dsyrk(1.0, A.T, trans=0, lower=0)


class ModalEstimator:
    """Figure 5-11 on a :class:`ReducedModel`: Kalman (a) + ZOH dynamics (b) + LQR tracking (c).

    Call :meth:`step` once per frame with ``Cq`` (2v, k), the x/y rows of the basis at the v
    measured vertices (the measurement matrix C of Eq. 5.5), the measured x/y displacements ``y``
    (2v,) in mm, interleaved (x0, y0, x1, …), and their information ``W`` as (v, 3) = (a, b, c) of
    each vertex's 2×2 ``Λm⁻¹``; ``y=None`` (no measurement) predicts only (the estimate holds).
    """

    def __init__(self, model: ReducedModel, dt: float, *, xy_rows: np.ndarray | None = None,
                 options: EstimatorOptions | None = None, use_cache: bool = True):
        self.model, self.dt = model, float(dt)
        self.o = o = options or EstimatorOptions()
        k = model.k
        A, B = continuous_system(model)
        self.Ad, self.Bd = discretize_zoh(A, B, self.dt)
        blocks = [self.Ad[:k, :k], self.Ad[:k, k:], self.Ad[k:, :k], self.Ad[k:, k:]]
        diag = [np.diag(b_).copy() for b_ in blocks]
        off = max(np.abs(b_ - np.diag(d_)).max() for b_, d_ in zip(blocks, diag))
        self._cxy_key, self._cxy = None, None
        self._ad_blocks = diag if off <= 1e-12 * max(1.0, np.abs(self.Ad).max()) else None
        self.G, self.riccati_from_cache = lqr_gain(model, self.dt, rho=o.rho, use_cache=use_cache)
        # Visible (x, y) rows of the basis: the feed-forward fits what the camera sees.
        if xy_rows is None:
            n3 = model.Phi.shape[0]
            xy_rows = np.sort(np.concatenate([np.arange(0, n3, 3), np.arange(1, n3, 3)]))
        Pxy = model.Phi[xy_rows]
        Wd = Pxy.T @ Pxy                                   # displacement metric on q
        S = model.S
        self.Wd, self.n_visible = Wd, len(xy_rows)
        self.Pxy = Pxy
        N0 = self._set_normal_equations(S)
        N = self.N
        # Sparsity weights (feedforward): each muscle's visible static response norm ‖Ψ_xy S_i‖
        # (mm per unit actuation), or their mean for a prior uniform in actuation.
        nrm = np.sqrt(np.diag(N))
        if o.sparsity_weighting not in ("response", "actuation"):
            raise EstimationError(f"sparsity_weighting must be 'response' or 'actuation', got "
                                  f"{o.sparsity_weighting!r}")
        self._sparsity_w = nrm if o.sparsity_weighting == "response" else np.full(len(nrm), nrm.mean())
        # A_m of the group prior: each actuator's muscle total (itself when not in a group).
        from .actuators import ACTUATOR_INDEX
        G = np.eye(N_ACTUATORS)
        for parts in o.sparsity_groups:
            for side in ("_l", "_r"):
                try:
                    idx = [ACTUATOR_INDEX[f"{name}{side}"] for name in parts]
                except KeyError as e:
                    raise EstimationError(f"sparsity_groups: no actuator {e.args[0]!r}") from None
                G[np.ix_(idx, idx)] = 1.0
        if not 0.0 <= o.sparsity_group_share <= 1.0:
            raise EstimationError(f"sparsity_group_share must be in [0, 1], got {o.sparsity_group_share!r}")
        self._muscle_total = G if o.sparsity_groups else None
        # Exact (pseudo-inverse, not ridged) projection onto the muscles' static span, for the
        # noise level σ̂ of what no actuation explains.
        ev, V = np.linalg.eigh(0.5 * (N0 + N0.T))
        keep = ev > 1e-12 * ev.max()
        self._span_solve = (V[:, keep] / ev[keep]) @ V[:, keep].T @ self.Fb      # (36, k)
        self.F = np.linalg.solve(N, self.Fb)               # (36, k): unconstrained a_ff = F q̂
        self.Pi = S @ self.F                               # projection onto the muscles' static span
                                                           # (of the generic face: the synthesis model)
        # Process noise Λp = Bd Σa Bdᵀ + residual (Eq. 5.4's G n_p); residual in mm RMS per mode.
        col_rms = np.sqrt((Pxy ** 2).mean(0)) + 1e-12
        qr = (o.residual_sigma_mm / col_rms) ** 2
        Qr = np.diag(np.concatenate([qr, qr / self.dt ** 2 * 0.25]))
        # Step responses over one frame of a unit actuation change, as in Bd.
        self.Qp = o.actuation_sigma ** 2 * (self.Bd @ self.Bd.T) + Qr
        self.Qp = 0.5 * (self.Qp + self.Qp.T)
        self.reset()

    # -- state ------------------------------------------------------------------------------------
    def _set_normal_equations(self, S: np.ndarray) -> np.ndarray:
        """The feed-forward's normal equations for the static responses ``S`` (k × 36); returns
        their unridged ``Sᵀ Wd S``."""
        o, Wd = self.o, self.Wd
        N0 = S.T @ Wd @ S
        N = N0 + o.ridge * np.trace(N0) / len(N0) * np.eye(len(N0))
        self.N, self.Fb = N, S.T @ Wd                      # normal equations of the feed-forward
        # Relaxation below the resting tone (a lower bound < 0) under the sparsity prior on |a|:
        # a = a⁺ − a⁻ with a⁺, a⁻ ≥ 0, whose normal matrix [[N, −N], [−N, N]] is singular along
        # a⁺ = a⁻; the ridge makes the split unique (a⁺ a⁻ = 0 at the minimum).
        self._N_split = None
        if o.feedforward_bounds is not None and o.feedforward_bounds[0] < 0:
            n_a = len(N)
            self._N_split = np.block([[N, -N], [-N, N]]) + (
                max(o.ridge, 1e-9) * np.trace(N0) / n_a * np.eye(2 * n_a))
        return N0

    def set_feedforward_responses(self, S: np.ndarray) -> None:
        """The static responses (k × 36) the feed-forward fits to the estimate: a face's own
        (``FaceTracker``'s insertion calibration).  The sparsity prior's threshold and weights,
        and the regulator's reference, stay the model's."""
        self._set_normal_equations(np.asarray(S, dtype=np.float64))

    def reset(self):
        k = self.model.k
        self.x = np.zeros(2 * k)          # Kalman estimate X̂
        self.xm = np.zeros(2 * k)         # synthesis model state Xm (driven by the actuations)
        self.P = self.Qp.copy()           # the placement frame is neutral and well known
        self.a = np.zeros(N_ACTUATORS)
        self.clip_count = 0
        # Feed-forward: last frame's solution (warm start) and the estimate at which the log
        # prior is linearised (the same vector; kept apart for clarity).
        self._ff_state = [None, np.zeros(N_ACTUATORS)]

    def feedforward(self, q: np.ndarray) -> np.ndarray:
        """``a_ff``: the actuation whose static response best explains the visible (x, y)
        displacement of ``Ψ q`` within the feed-forward bounds, under a sparsity prior.

        The MAP estimate ``argmin_a ½ ‖Ψ_xy (S a − q)‖² + Σ_i λ_i ε log(|a_i| + ε)`` on the bounds;
        it is the reference ``X_ref = [S a_ff, ·]`` that the regulator of Eq. 5.10–5.12 makes the
        synthesis model track, and through ``Bd a`` in :meth:`predict` (certainty equivalence) it is
        also the Kalman filter's input, so the prior shapes the estimate ``q̂`` as well.

        * **Why a prior.**  In 2-D, several muscles explain nearly the same image motion (the
          buccinator and risorius beside a moved zygomatic insertion, the sphincter beside the lip
          seam's flow error); a bounded least-squares fit spreads the motion over all of them, so
          inactive groups light up even with the analysing model itself generating the clip.
          Facial expressions use few muscles: the log prior Σ log(a_i + ε) (a scale mixture that
          favours exact zeros) says so.  Its majorise–minimise step is a weighted L1 term with
          weights ``ε / (a_i + ε)`` at the current estimate (Candès, Wakin & Boyd 2008), i.e. the
          linear term ``b → b − λ ⊙ w`` of :func:`box_least_squares` (a ≥ 0; for |a| see
          "Relaxation").  One step per frame,
          at the previous frame's estimate: actuations change little in a frame interval.
        * **Threshold.**  ``λ_i = z σ̂ ‖Ψ_xy S_i‖``: a muscle at rest is recruited only when the
          estimate's unexplained displacement projected on its normalised visible response exceeds
          ``z σ̂`` — the universal-threshold form of the lasso (Donoho & Johnstone) with the noise
          level estimated from the data (as in the scaled lasso, Sun & Zhang 2012): ``σ̂`` = RMS
          (mm per visible coordinate) of the part of ``Ψ_xy q`` *outside* the span of the 36 static
          responses, which no actuation can explain (flow error, model mismatch).  ``z`` is large
          because flow errors are correlated over the flow's windows: a projection averages far
          fewer independent errors than it has coordinates.  The threshold scales with each
          muscle's visible response, so it is the same test for a small muscle (palpebral
          orbicularis, depressor labii) as for a large one; a prior uniform in actuation
          (``sparsity_weighting="actuation"``) measured worse at the same z = 20: it favours
          large-response muscles (anger's palpebral read as orbital orbicularis, same-model
          landmark RMS 0.45 → 0.57 px; the combination's small depressor labii lost, r −0.18).
        * **Parts of one muscle** (``sparsity_groups``; the ``accurate`` preset groups the parts
          of the frontalis, the orbicularis oculi and the orbicularis oris, ``MUSCLE_PARTS``).
          The orbicularis oculi's orbital part (AU6) and palpebral part (AU7) are one sphincter;
          their visible static responses are nearly collinear (cosine 0.944: the palpebral's lid
          motion is a tighter version of the orbital's ring), so with a prior
          per part the estimator picks one of them all or nothing, on the few per cent of motion
          at the lids where the flow is least reliable — and the log prior then keeps the choice
          (its MM weights follow the previous frame).  Round trip, finest flow window σ 5 px:
          anger's palpebral is found (perturbed landmark RMS 0.66 → 0.54 px against σ 7 px) but
          the combination's right orbital (true 0.24) is read as palpebral 0.55 (0.36 → 0.49 px;
          on two of three noise/head-motion seeds).  Sharing half of each part's prior with its
          muscle's total, ``(1 − s) log(a_i + ε) + s log(A_m + ε)`` with s = ½, lets the active
          muscle's other part take what the data give it (combination 0.49 → 0.38 px; 0.36 with
          σ 7 px and a prior per part) without freeing it entirely: with s = 1 the split between
          the two parts is left to the flow alone and drifts (smile_left's palpebral rises to
          0.44 while the orbital relaxes, vertex RMS 0.25 → 0.29 px); s = ¾: 0.27 px.  Grouping
          the orbicularis oculi alone or all three multi-part muscles measured the same (mean
          landmark RMS 0.262 / 0.261 px).  (A prior per part but a fresh MM start every frame —
          no memory of the previous choice — does not help: combination 0.45 px.)  Sharing the prior
          within each of the thesis's muscle groups (Fig. 6-6, per side; with the relaxation) took
          the smile's crosstalk from 0.19 to 0.11 on the round trip's clips, but on two more
          noise/head-motion seeds the left-only smile lost its lip-down group (r 0.92 → 0.51,
          0.95 → 0.85) and the combination's crosstalk rose on one (0.16 → 0.21): not taken.
        * **Relaxation** (a lower bound below 0; ``feedforward_bounds = (−0.1, 1.5)``).  The
          placement frame is taken as neutral, but a neutral face is not slack: its muscles hold a
          resting tone and can relax below it, a small *negative* actuation relative to the
          placement frame.  The prior is on ``|a|``: with ``a = a⁺ − a⁻`` (``a⁺ ∈ [0, hi]``,
          ``a⁻ ∈ [0, −lo]``), each part has its own MM weights and the same threshold, so a relaxation
          needs the same evidence as a contraction (the grouped prior of the muscle's parts
          applies to contraction).  Round trip (``accurate``, perturbed model): a corrugator
          relaxing under the lifted frontalis keeps the inner brows where the perturbed face puts
          them, raise_brow's landmark RMS 0.43 → 0.38 px (two more noise/head-motion seeds:
          0.43 → 0.38, 0.42 → 0.36), the combination 0.36 → 0.32 px (0.36 → 0.33, 0.37 → 0.35); the
          left-only smile's largest inactive group 0.53 → 0.20, its ``_r`` / ``_l`` 0.11 → 0.05.
          The same-model rows lose a little (raise_brow 0.12 → 0.21 px, all within their goals):
          flow errors can now be explained by a relaxation too.  −0.15 measured 0.35 / 0.32 px but
          the smile's orbicularis oris (relaxed at the bound) raised the left-only smile's inactive
          group to 0.30; −0.2: 0.34 px / 0.40; −0.075 and −0.05 let the buccinator take the
          left-only smile's corner instead (0.44, 0.47).  A prior 1.25× stronger on relaxation lost
          the left-only smile's gain (0.53); 0.75× raised anger's and the smile's crosstalk (0.10,
          0.20).  The sparsity z = 20 still measured best with relaxation (z 12 / 16 / 26: the
          smile's crosstalk 0.30 / 0.19, the combination's landmarks 0.49 px at 26).
        * **Consequences.**  The estimator is scale-equivariant (σ̂ and the data scale together)
          while no bound is active (−0.1 is absolute: a relaxation at the bound stays there);
          an estimate that is *exactly* a static response has σ̂ = 0, so the prior vanishes and
          ``a*`` is recovered exactly (the acceptance test of Figure 5-11's loop (c)).

        Stateful: the prior is linearised at the previous call's result (one call per frame, from
        :meth:`control`; :meth:`reset` clears it).  ``sparsity = 0`` gives the plain bounded least
        squares; unbounded feed-forward (``feedforward_bounds=None``) has no prior (it needs bounds).
        """
        b = self.Fb @ q
        if self.o.feedforward_bounds is None:
            return np.linalg.solve(self.N, b)
        lo, hi = self.o.feedforward_bounds
        warm, a_prev = self._ff_state
        lam = 0.0
        if self.o.sparsity > 0:
            r = q - self.model.S @ (self._span_solve @ q)          # outside the muscles' span
            lam = self.o.sparsity * float(np.sqrt(max(r @ self.Wd @ r, 0.0) / self.n_visible))
        if lam <= 0:
            a = box_least_squares(self.N, b, lo, hi, x0=warm)
        else:
            eps = self.o.sparsity_eps
            ap = np.maximum(a_prev, 0.0)
            mm = eps / (ap + eps)                        # MM weights of Σ log(a_i + ε)
            if self._muscle_total is not None:           # ... mixed with those of Σ log(A_m + ε)
                share = self.o.sparsity_group_share
                mm = (1.0 - share) * mm + share * (eps / (self._muscle_total @ ap + eps))
            threshold = lam * self._sparsity_w
            if self._N_split is None:
                a = box_least_squares(self.N, b - threshold * mm, lo, hi, x0=warm)
            else:                                        # a = a⁺ − a⁻ ("Relaxation")
                mm_relax = eps / (np.maximum(-a_prev, 0.0) + eps)
                n_a = len(b)
                x0 = None if warm is None else np.concatenate([np.maximum(warm, 0.0), np.maximum(-warm, 0.0)])
                z = box_least_squares(self._N_split,
                                      np.concatenate([b - threshold * mm, -b - threshold * mm_relax]),
                                      0.0, np.concatenate([np.full(n_a, hi), np.full(n_a, -lo)]), x0=x0)
                a = z[:n_a] - z[n_a:]
        self._ff_state = [a, a]
        return a

    def reference(self, x: np.ndarray, a_ff: np.ndarray) -> np.ndarray:
        """``X_ref``: the static response of ``a_ff`` and the estimate's velocity projected on the
        muscles' span."""
        k = self.model.k
        return np.concatenate([self.model.S @ a_ff, self.Pi @ x[k:]])

    def control(self, x_est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c) ``a = a_ff − 𝒢 (Xm − X_ref)`` (the optimal regulator, Eq. 5.10–5.12: 𝒢 from the
        steady-state Riccati solution), clipped to the working range. Returns (a, a_unclipped)."""
        k = self.model.k
        a_ff = self.feedforward(x_est[:k])
        a = a_ff - self.G @ (self.xm - self.reference(x_est, a_ff))
        lo, hi = ACTUATION_RANGE
        clipped = np.clip(a, lo, hi)
        self.clip_count += int(np.count_nonzero(clipped != a))
        return clipped, a

    def predict(self):
        """(b) ``X̂⁻ = Ad X̂ + Bd a`` and ``P⁻ = Ad P Adᵀ + Λp`` (the dynamics loop of Eq. 5.4,
        discretised with zero-order hold at the frame interval).

        The modal system is diagonal, so ``Ad`` is four diagonal k×k blocks and ``Ad P Adᵀ`` is
        row/column scalings (O(k²) instead of O(k³)).
        """
        self.x = self.Ad @ self.x + self.Bd @ self.a
        if self._ad_blocks is None:
            self.P = self.Ad @ self.P @ self.Ad.T + self.Qp
        else:
            d11, d12, d21, d22 = self._ad_blocks
            k = self.model.k
            P = self.P
            T1 = d11[:, None] * P[:k] + d12[:, None] * P[k:]          # rows of Ad P
            T2 = d21[:, None] * P[:k] + d22[:, None] * P[k:]
            Pn = np.empty_like(P)
            Pn[:k, :k] = T1[:, :k] * d11[None, :] + T1[:, k:] * d12[None, :]
            Pn[:k, k:] = T1[:, :k] * d21[None, :] + T1[:, k:] * d22[None, :]
            Pn[k:, :k] = T2[:, :k] * d11[None, :] + T2[:, k:] * d12[None, :]
            Pn[k:, k:] = T2[:, :k] * d21[None, :] + T2[:, k:] * d22[None, :]
            self.P = Pn + self.Qp
        self.P = 0.5 * (self.P + self.P.T)

    def correct(self, Cq: np.ndarray, y: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, float]:
        """(a) information-form Kalman correction with a block-diagonal 2×2 ``Λm(t)`` (Eq. 5.6–5.8,
        with each frame's Λm(t) of Eq. 3.12–3.13 through 𝓜 as the measurement noise, §5.4).

        ``Cq`` (2v, k): x/y rows of the basis for the measured vertices, interleaved (x0, y0, x1, …);
        ``y`` (2v,) mm; ``W`` (v, 3) information (a, b, c).  Returns (innovation (2v,), NIS per DOF).
        """
        k = self.model.k
        q = self.x[:k]
        # x and y rows as contiguous blocks (cached per measurement matrix): strided views
        # would make every elementwise pass below read memory twice as slowly.
        if self._cxy_key is not Cq:
            self._cxy = (np.ascontiguousarray(Cq[0::2]), np.ascontiguousarray(Cq[1::2]))
            self._cxy_key = Cq
        Cx, Cy = self._cxy
        nu = y - Cq @ q
        # Whitening by each vertex's 2×2 Cholesky factor (Λm⁻¹ = L Lᵀ): J = CwᵀCw with
        # Cw = Lᵀ C, one symmetric rank-k product (BLAS syrk) — O(k² m) with half the flops.
        a, b, c = W[:, 0:1], W[:, 1:2], W[:, 2:3]
        l11 = np.sqrt(np.maximum(a, 0.0))
        l21 = np.where(l11 > 0, b / np.maximum(l11, 1e-300), 0.0)
        l22 = np.sqrt(np.maximum(c - l21 * l21, 0.0))
        nv = len(Cx)
        Cw = np.empty((2 * nv, k))
        np.multiply(l11, Cx, out=Cw[:nv])
        Cw[:nv] += l21 * Cy
        np.multiply(l22, Cy, out=Cw[nv:])
        nux, nuy = nu[0::2], nu[1::2]
        nuw = np.concatenate([l11[:, 0] * nux + l21[:, 0] * nuy, l22[:, 0] * nuy])
        Ju = _syrk(Cw)
        J = Ju + np.triu(Ju, 1).T                          # Cᵀ Λm⁻¹ C
        g = Cw.T @ nuw                                     # Cᵀ Λm⁻¹ ν
        self._info = (Cw, nuw, J, g, self.x.copy(), self.P.copy())
        self._update(J, g)
        nis = float(nuw @ nuw)
        return nu, nis / max(len(nu), 1)

    def _update(self, J: np.ndarray, g: np.ndarray):
        """Information-form update of ``(x, P)`` with ``J = CᵀΛm⁻¹C`` and ``g = CᵀΛm⁻¹ν``."""
        k = self.model.k
        Pq = self.P[:, :k]
        Pqq = Pq[:k]
        # Woodbury: P⁺ = P − Pq (I + J Pqq)⁻¹ J Pqᵀ ; x⁺ = x + P⁺ Eᵀ Cᵀ Λm⁻¹ ν
        Xs = np.linalg.solve(np.eye(k) + J @ Pqq, J)
        P_new = self.P - Pq @ Xs @ Pq.T
        self.P = 0.5 * (P_new + P_new.T)
        self.x = self.x + self.P[:, :k] @ g

    def correct_reweighted(self, weights: np.ndarray) -> None:
        """Redo the last :meth:`correct` from the same prior with each vertex's information scaled
        by ``weights`` (v,) in [0, 1] (the IRLS step of a robust correction).

        Exactly ``correct(Cq, y, W * weights[:, None])`` — the whitened rows scale by √w, so
        ``J_w = J − Σ_i (1 − w_i) J_i`` and likewise ``g``: a low-rank downdate over the
        down-weighted vertices only (usually a small fraction) instead of a new O(k²m) product.
        """
        Cw, nuw, J, g, x0, P0 = self._info
        nv = len(weights)
        d = 1.0 - np.asarray(weights, dtype=np.float64)
        sel = np.flatnonzero(d > 0)
        rows = np.concatenate([sel, sel + nv])
        if len(rows):
            dr = np.concatenate([d[sel], d[sel]])
            Cs = Cw[rows]
            J = J - Cs.T @ (dr[:, None] * Cs)
            g = g - Cs.T @ (dr * nuw[rows])
        self.x, self.P = x0.copy(), P0.copy()
        self._update(J, g)

    def advance_model(self):
        """Drive the synthesis model with the actuation just issued (loop c)."""
        self.xm = self.Ad @ self.xm + self.Bd @ self.a

    def step(self, Cq=None, y=None, W=None):
        """One frame of Figure 5-11: predict (b), correct (a), control (c). Returns (a, nu, nis)."""
        self.predict()
        nu, nis = None, 0.0
        if y is not None:
            nu, nis = self.correct(Cq, y, W)
        elif self.o.hold_leak > 0:
            self.x *= (1.0 - self.o.hold_leak)
        self.a, self._a_raw = self.control(self.x)
        self.advance_model()
        return self.a, nu, nis


# ------------------------------------------------------------------------------------------------
# The face tracker: frames in, actuations out (streaming)
# ------------------------------------------------------------------------------------------------
@dataclass
class FrameResult:
    """One analysed frame (team brief's contract)."""

    actuations: np.ndarray          # (36,) clipped to the working range
    modal: np.ndarray               # (k,) Kalman estimate in the physics' eigen-coordinates
    # (n, 3) mm: U @ actuations (what Blender shows) plus, with ``residual_motion``, the measured
    # motion the muscles do not explain (FaceTracker.residual_motion)
    displacements: np.ndarray
    landmarks_px: np.ndarray        # (14, 2) in LANDMARK_NAMES order, of the face U a (as Blender)
    pose: tuple                     # (tx, ty, scale, roll_deg)
    innovation: float               # RMS innovation of the measured vertices (px)
    confidence: float               # [0, 1]
    success: bool
    # (36, 2) the insertions' calibrated shifts (fraction of each muscle's length, x and y) the
    # frame's U was built with (TrackerOptions.calibrate_insertions), else None
    insertion_shift: np.ndarray | None = None


def _sample_at(image: np.ndarray, pts: np.ndarray, border) -> np.ndarray:
    """Bilinear samples of ``image`` at (N, 2) float points, (N, channels).

    ``cv2.remap`` takes maps of fewer than 32767 columns, so the points are laid out as rows of
    4096 (a face of 640×360 footage already has more pixels than one row may hold).
    """
    import cv2
    n = len(pts)
    width = 4096
    rows = -(-n // width)
    grid = np.zeros((rows * width, 2), np.float32)
    grid[:n] = pts
    grid = grid.reshape(rows, width, 2)
    out = cv2.remap(image, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return out.reshape(rows * width, -1)[:n]


def _rot(deg):
    t = np.deg2rad(deg)
    return np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])


#: Frame types a tracker takes, and the grey level each one calls white.
FRAME_WHITE = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0,
               np.dtype(np.float32): 1.0, np.dtype(np.float64): 1.0}


def check_frame(img) -> np.ndarray:
    """A video frame as the tracker takes it, or one clear :class:`EstimationError`.

    Grey (H, W) or (H, W, 1), or BGR (H, W, 3) as OpenCV decodes it; ``uint8``, ``uint16`` or
    float in [0, 1] with no NaN (a float frame of 0..255 would otherwise read as almost black
    and white, and every frame would fail).  Returned unconverted (the caller's resampling keeps
    the frame's own type), a (H, W, 1) frame as (H, W).
    """
    a = np.asarray(img)
    if a.dtype not in FRAME_WHITE:
        raise EstimationError(f"a frame must be a uint8, uint16 or float image, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or a.size == 0:
        raise EstimationError(f"a frame must be a grey (H, W) or BGR (H, W, 3) image, got shape "
                              f"{a.shape}")
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)):
            raise EstimationError("a frame has NaN or infinite grey levels")
        if a.min() < 0.0 or a.max() > 1.0:
            raise EstimationError(f"a float frame must hold grey levels in [0, 1], got "
                                  f"{a.min():g}..{a.max():g} (divide 8-bit levels by 255)")
    return a


def _as_gray_float(img, shape=None) -> np.ndarray:
    """:func:`check_frame`, then grey float32 in [0, 1] of the placement frame's ``shape``."""
    a = check_frame(img)
    white = FRAME_WHITE[a.dtype]
    if a.ndim == 3:
        import cv2
        a = cv2.cvtColor(a if a.dtype != np.float64 else a.astype(np.float32), cv2.COLOR_BGR2GRAY)
    if shape is not None and a.shape != shape:
        raise EstimationError(f"frame is {a.shape[1]}x{a.shape[0]} but the placement frame was "
                              f"{shape[1]}x{shape[0]}")
    return a.astype(np.float32) / np.float32(white) if white != 1.0 else a.astype(np.float32)


def _flow_function():
    """``solver.flow.estimate_flow`` (the probabilistic flow of ch. 3)."""
    from .flow import estimate_flow
    return estimate_flow


@dataclass
class TrackerOptions:
    n_modes: int = 20                   # eigenmodes in the reduced basis (plus the 36 static responses)
    flow_levels: int = 4
    # Plain (not edge-aware) flow windows.  Measured on the round trip (perturbed landmark RMS px,
    # with the feed-forward's sparsity prior), plain → edge-aware on the two finest levels (σr 0.5):
    # two passes raise_brow 0.38 → 0.42, combination 0.36 → 0.47, anger 0.66 → 0.52, and the
    # combination's / same-model disgust's crosstalk 0.13 / 0.08 → 0.16 / 0.15; one pass
    # raise_brow 0.39 → 0.41, combination 0.38 → 0.47, smile's crosstalk 0.03 → 0.18, anger
    # 0.88 → 0.61.  Plain windows meet more of the goals; edge-aware ones follow a small patch
    # (anger's inner brows) better.  Edge-aware windows on every level: raise_brow 0.92 (one pass).
    # On the real clip (one pass, σ 5 finest) they tracked the laughing mouth's corners worse: 95th
    # percentile 9.6 against 6.0 px from a Lucas–Kanade track, 78 clipped actuations against 23.
    flow_options: dict = field(default_factory=lambda: {"edge": None})
    pad: float = 0.15                   # face box padding for the flow roi (fraction of its size)
    correlation_area: float = 16.0      # px² over which flow errors are correlated (Λm inflation)
    min_support: float = 1.0            # pixel-equivalents for a vertex to be measured
    inlier_px: float = 1.5              # posterior-residual gate (px) for the confidence
    confidence_threshold: float = 0.45  # below: the frame is not used (estimate holds)
    lost_after: int = 2                 # consecutive low-confidence frames before searching
    search_threshold: float = 0.6       # NCC score that counts as "found"
    search_on_failure: bool = True      # a failed frame searches at once and, when the face is
    search_min_shift_px: float = 3.0    # ... this far from where it was expected, measures again
    ncc_range: tuple = (0.4, 0.8)       # synthesised-vs-frame correlation mapped to [0, 1] confidence
    # Fixed-point iterations inverting the synthesis warp.  They converge where the displacement
    # is compressed (|∇D| < 1; anger's squeezed lids need about six) but not where it stretches
    # more than 2× (the skin above a lid under a lifted brow).  Newton steps on D's Jacobian, kept
    # per node where they did better, were measured (accurate, six iterations first): raise_brow
    # 0.43 → 0.39 px and the left-only smile's crosstalk 0.53 → 0.50, but the combination 0.37 →
    # 0.41 and anger 0.35 → 0.37 — no clear gain for the extra code, not taken.  `accurate` uses 6
    # (anger 0.58 → 0.35 px, same model 0.41 → 0.26); `fast` keeps 3 (with one pass and the σ 5
    # window, 6 took anger 0.68 → 0.53 and the combination 0.42 → 0.38 but lost raise_brow's goal,
    # 0.38 → 0.43, and raised the smile's crosstalk 0.17 → 0.21).  With `accurate`'s variational
    # refinement of the flow: 3 steps raise_brow 0.39 / anger 0.45 px, 4: 0.46 / 0.32, 6: 0.43 / 0.30.
    # With the feed-forward's relaxation (bounds −0.1 … 1.5), `fast` with 6: anger 0.68 → 0.53,
    # the combination 0.40 → 0.35, raise_brow 0.30 → 0.36 and the smile's crosstalk 0.17 → 0.21 —
    # no goal met or lost, about 4 % more time a frame; 4: 0.60 / 0.34 / 0.38 / 0.21.  Kept at 3.
    warp_iterations: int = 3
    # Newton steps after them where the warp stretches the skin (FaceTracker._newton_inverse):
    # the fixed point converges at the rate |∇D| and not at all beyond 2× stretch.  Measured
    # (`accurate`, the round trip's perturbed clips, landmark / vertex RMS px): raise_brow 0.38 /
    # 0.35 → 0.33 / 0.27, anger 0.30 → 0.31, the combination 0.32 → 0.33 (two more noise/head-motion
    # seeds: raise_brow 0.38 / 0.36 → 0.31 / 0.27 and 0.36 / 0.35 → 0.33 / 0.27, the combination
    # 0.33 → 0.35 and 0.35 → 0.36); same model, raise_brow 0.21 → 0.07 and surprise 0.19 → 0.08.
    # Newton everywhere instead, or wherever the fixed point's residual exceeds 0.05 or 0.2 px:
    # raise_brow 0.32 / 0.26 but anger 0.33 and the combination 0.35 (over both their goals): in
    # the compressed skin at the inner brows the steps find other solutions of a map that nearly
    # folds.  Stretch above 1.0: anger 0.32, the combination 0.35; above 1.5: raise_brow 0.34 / 0.29.
    # `fast`: raise_brow's vertices 0.35 → 0.32, anger 0.68 → 0.59, the combination 0.40 → 0.37.
    # About 0.3 ms a synthesis on the round trip's face when it runs.
    warp_newton_iterations: int = 4
    warp_newton_stretch: float = 1.2    # ... taken where det(I + ∇D) exceeds this
    sample_step: int = 2                # 𝓜 samples the flow every 2nd pixel in x and y
    warp_step: int = 2                  # grid spacing (px) of the synthesis warp's fixed point
    model_sigma_px: float = 0.25        # floor of the vertex measurement s.d. (model error), px
    huber_px: float = 1.0               # Huber knee of the robust correction, px
    robust_passes: int = 2              # IRLS passes of the robust correction (0 = plain Kalman)
    feedforward_on: str = "measured"    # "measured" vertices or "all" vertices for a_ff's fit
    # The displacements report the observed motion: the muscles' response U a plus, at each
    # measured vertex, the posterior share of the measured motion it does not explain
    # (:meth:`FaceTracker.residual_motion`).  False: exactly U a, what the shape keys show.
    # (The landmarks are always U a's, as the .blend shows them.)
    residual_motion: bool = True
    # The prior variance σu² of that share: "region" — the residual's own mean square in each
    # region window, spread to the vertices as §5.3's coarse level spreads the region motions;
    # "frame" — one mean square over the whole frame.  The generic face's mismatch is local (a
    # moved insertion, a stiffer region), so a frame-wide σu² took too little where the face
    # differs and too much where it does not.  Measured on the round trip (accurate, vertices px,
    # perturbed), frame → region: disgust 0.28 → 0.25, raise_brow 0.27 → 0.24, smile 0.24 → 0.23;
    # same model 0.09 → 0.10.  That σu² scaled by 0.5 or 2 (iterated passes, the fixed nodes'
    # share): anger 0.270 → 0.274 either way, disgust 0.198 → 0.201 / 0.204 — it is not too small.
    residual_variance: str = "region"
    # The share is also reported at the fixed nodes (the pose's): they hold no muscle response,
    # but the skin over them can still slide — the procerus drags the skin over the nasal root,
    # and where bone ends under a face is not where the generic face's fixed regions end.  Their
    # prior is the rigid pose (U a = 0 there) with σu² from the free vertices' residual around
    # them (the same region windows); the pose itself is still fitted to them as before.
    residual_on_fixed: bool = True
    # One more analysis-by-synthesis pass for that share, after the control: the placement frame
    # warped by the displacements it would report (U a plus the share) and the flow from it measure
    # what is still left, so the share is taken of a measurement made around the observed motion,
    # not around the muscles' response (a windowed flow underestimates a large local residual).
    # It does not feed the estimate: the actuations, landmarks and pose stay as they are.  One more
    # synthesis and flow a frame (`accurate` only).  Round trip, accurate, vertices px: disgust
    # 0.252 → 0.237, anger 0.296 → 0.286, raise_brow 0.241 → 0.226, the smile 0.230 → 0.233.
    # Repeating that pass around each new share converges slowly (two / three: anger 0.270 →
    # 0.268 / 0.268, disgust 0.198 → 0.194 / 0.193, the smile 0.213 → 0.216 / 0.218): not taken.
    # Its flow with finer windows (σ 3 / 5 px) measured the same (anger 0.269); with a weaker
    # variational smoothness (α 3 instead of 10) every case's vertices got worse (anger 0.311).
    residual_pass: bool = False
    # Per-subject calibration of the linear muscles' insertions (FaceTracker.insertion_shift; the
    # thesis's §8.6 names its "generic muscles and attachments" as a limit of the model): the
    # generic face's insertions are not this face's, and a moved insertion is otherwise imitated
    # by other muscles (a buccinator beside a zygomatic).  Each frame's measurement adds to a
    # least-squares estimate of every linear muscle's insertion shift (a fraction of its length,
    # in x and y) from the first-order change of its response (solver.muscles.insertion_derivatives);
    # the feed-forward, the landmarks and the displacements use the calibrated responses
    # U + ∂U/∂s · s, which are also the shape keys of the .blend (ConversionResult.muscle_responses).
    calibrate_insertions: bool = False
    # Round trip (accurate, perturbed, three noise/head-motion seeds): prior s.d. 0.1 and deflation
    # 100 miss 5 goals, every crosstalk goal met on all three; the former 0.05 / 300 missed 6 (the
    # left-only smile's buccinator on two seeds), and 9 before _update_insertion_shift's equations
    # were in the shift from the generic insertions.  The two together set how far the data may
    # move a shift: 0.05 / 30 measured the same as 0.1 / 100.
    insertion_prior: float = 0.1        # s.d. of the prior on each shift (fraction of the length)
    insertion_limit: float = 0.1        # |shift| at most this (the first-order model's reach)
    # The measurement's information is divided by this before it meets the prior: flow errors are
    # correlated over the flow's windows and biased over frames, so a frame's ~1000 vertices carry
    # far fewer independent constraints than their count.
    insertion_deflation: float = 100.0
    iterations: int = 2                 # at most this many analysis-by-synthesis passes per frame
    iteration_tol_px: float = 0.1       # ... stopping when a pass moves the estimate less (RMS px)
    # The head pose the first pass starts from: the last pose advanced by its last frame-to-frame
    # change (constant velocity), so the flow measures the head's acceleration, not its speed.
    # It engages from pose_prediction_px of translation a frame, fully at twice that: slower heads
    # are within the flow's reach anyway, and there a prediction would only carry the pose's noise
    # into the next start (one pass: the smile's crosstalk 0.03 → 0.16 on the round trip).
    pose_prediction: bool = True
    pose_prediction_px: float = 1.5
    estimator: EstimatorOptions = field(default_factory=EstimatorOptions)   # (or a dict of its fields)


class FaceTracker:
    """Figure 5-11 driven by video, with rigid pose and lost-and-found (streaming, O(1) memory).

    Each frame is compared with the *synthesised* placement frame: the placement image warped by the
    model's predicted non-rigid motion and the current pose (analysis-by-synthesis).  The flow from
    that synthetic frame to the real one is the residual motion, mapped onto the mesh by 𝓜 (§5.3):
    the fixed nodes give the rigid pose (§8.4, :mod:`solver.pose`), the other vertices the
    non-rigid measurement of the Kalman filter.  Measuring against the placement frame instead of
    the previous frame keeps the estimate from drifting (frame-to-frame flow integrates its errors).
    Up to ``iterations`` passes per frame re-synthesise with the latest estimate (an iterated Kalman
    update from the same prior), because a windowed flow under-estimates strongly local motion in
    one pass.  A frame whose confidence (information coverage × posterior-residual inliers ×
    synthesised-vs-real correlation) is below ``confidence_threshold`` is not used: the estimate
    holds; after ``lost_after`` such frames the face is searched for by normalised correlation with
    the placement-frame patch (no flow is computed until it is found).
    ``step(gray, flow, cov)`` with a given prev→current flow integrates frame to frame instead.
    ``flow_function`` replaces :func:`solver.flow.estimate_flow` (same signature and returns), for
    diagnostics such as ``benchmarks/bench_roundtrip.py --reference-flow``.

    Frames (``first_frame_gray`` and each :meth:`step`'s) are grey or BGR, ``uint8``, ``uint16`` or
    float in [0, 1], all of the placement frame's size (:func:`check_frame`).  Run the loop inside
    :class:`solver.pipeline.SingleThreadedTracking` for the command line's exact numbers.
    """

    def __init__(self, model, physics, placement, first_frame_gray, fps, *, flow_function=None, **options):
        from .mapping import build_mapping
        from .pose import Pose
        opts = TrackerOptions()
        for key, value in options.items():
            if not hasattr(opts, key):
                raise EstimationError(f"unknown FaceTracker option {key!r}")
            setattr(opts, key, value)
        if isinstance(opts.estimator, dict):       # e.g. a quality preset's {"sparsity_groups": ...}
            try:
                opts.estimator = EstimatorOptions(**opts.estimator)
            except TypeError as e:
                raise EstimationError(f"estimator options: {e}") from None
        self.o = opts
        if not (np.isfinite(fps) and fps > 0):
            raise EstimationError(f"fps must be a positive number, got {fps!r}")
        self.fps = float(fps)
        self.model, self.physics, self.placement = model, physics, placement
        self.ref = _as_gray_float(first_frame_gray)
        if np.ptp(self.ref) < 2.0 / 255.0:
            raise EstimationError("the placement frame is one flat grey level (a black or blank "
                                  "frame): there is no face in it to track")
        if tuple(placement.image_size) != (self.ref.shape[1], self.ref.shape[0]):
            raise EstimationError(f"placement is for a {placement.image_size[0]}x{placement.image_size[1]}"
                                  f" image but the frame is {self.ref.shape[1]}x{self.ref.shape[0]}")
        self.rm = reduced_model(physics, n_modes=opts.n_modes)
        self.mapping = build_mapping(model, placement, correlation_area=opts.correlation_area)
        m = self.mapping
        n = m.n_vertices
        self.L = float(placement.scale) * _rot(placement.roll_deg) @ np.diag([1.0, -1.0])  # mm → px
        self.L_inv = np.linalg.inv(self.L)
        fixed = np.asarray(model.fixed, bool)
        self.fixed_idx = np.flatnonzero(fixed & (m.support >= opts.min_support))
        if len(self.fixed_idx) < 3:
            self.fixed_idx = np.flatnonzero(fixed)
        center = m.vertex_px[np.flatnonzero(fixed)].mean(0)
        self.pose0 = Pose(center=(float(center[0]), float(center[1])))
        self.meas_idx = np.flatnonzero(~fixed & (m.support >= opts.min_support))
        if opts.residual_variance not in ("region", "frame"):
            raise EstimationError("residual_variance must be 'region' or 'frame', got "
                                  f"{opts.residual_variance!r}")
        # σu² per region window → vertices (residual_motion): (regions × v) sums, (v × regions) spread.
        v_region = np.asarray(model.vertex_region, dtype=np.int64)[self.meas_idx]
        self._region_sum = sp.csr_matrix((np.ones(len(v_region)), (v_region, np.arange(len(v_region)))),
                                         shape=(m.coarse_weights.shape[1], len(v_region)))
        self._region_spread = np.ascontiguousarray(m.coarse_weights[self.meas_idx])
        # Where the displacements add the residual share: the measured vertices, then (with
        # residual_on_fixed) the fixed nodes the pose is fitted to.
        self._residual_fixed = self.fixed_idx if opts.residual_on_fixed else np.zeros(0, np.int64)
        self.residual_idx = np.concatenate([self.meas_idx, self._residual_fixed])
        self._fixed_spread = np.ascontiguousarray(m.coarse_weights[self._residual_fixed])
        self._last_fixed = None           # (placement px (f, 2), Λm⁻¹ (a, b, c)) at those nodes
        rows = np.empty(2 * len(self.meas_idx), np.int64)
        rows[0::2], rows[1::2] = 3 * self.meas_idx, 3 * self.meas_idx + 1
        self.Cq = np.ascontiguousarray(self.rm.Phi[rows])
        allrows = np.empty(2 * n, np.int64)
        allrows[0::2], allrows[1::2] = np.arange(0, 3 * n, 3), np.arange(1, 3 * n, 3)
        self.Phi_xy = np.ascontiguousarray(self.rm.Phi[allrows])          # (2n, k)
        self.U_xy = np.asarray(self.rm.U)[allrows]                        # (2n, 36)
        # The feed-forward fits the static responses to the estimate where the camera sees the face
        # (measured vertices), not where Ψq is only an extrapolation.
        ff_rows = rows if opts.feedforward_on == "measured" else allrows
        self.est = ModalEstimator(self.rm, 1.0 / self.fps, xy_rows=ff_rows, options=opts.estimator)
        self.lm_idx = np.array([model.landmarks[name] for name in LANDMARK_NAMES])
        self._allrows = allrows
        self._U0 = np.asarray(self.rm.U)
        self._dU = None
        if opts.calibrate_insertions:
            if not (opts.insertion_prior > 0 and opts.insertion_limit > 0 and opts.insertion_deflation > 0):
                raise EstimationError("insertion_prior, insertion_limit and insertion_deflation must be > 0")
            from .physics import insertion_derivatives
            dU = insertion_derivatives(model, physics)                      # (3n, 36, 2) mm
            self._dU = dU.transpose(0, 2, 1).reshape(3 * n, 2 * N_ACTUATORS)  # columns: x of 36, y of 36
            self._shift_cols = np.flatnonzero(np.abs(self._dU).max(0) > 0)    # linear muscles' x, y
            # ∂U/∂s at the measured vertices in placement px (v, 2, m)
            dU_xy = self._dU[allrows].reshape(n, 2, 2 * N_ACTUATORS)[self.meas_idx][:, :, self._shift_cols]
            self._dU_meas_px = np.ascontiguousarray(np.einsum("ij,vjk->vik", self.L, dU_xy))
            # modal coordinates of the derivatives on the feed-forward's rows (its Ψ_xy)
            self._dS = np.linalg.lstsq(self.est.Pxy, self._dU[ff_rows], rcond=None)[0]
        # Re-acquisition template: the placement frame's face box (normalised cross-correlation).
        x0, y0, x1, y1 = m.box
        self.template = (self.ref[y0:y1, x0:x1] * 255).astype(np.uint8)
        self.template_center = np.array([(x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0])
        # Dense displacement canvas over the padded placement box (the synthesis warp's field).
        self.canvas_box = m.padded_box(0.35)
        self.meas_map = m.subsampled(max(1, int(opts.sample_step)), origin=self.canvas_box[:2])
        self._canvas_setup()
        self._flow = flow_function or _flow_function()
        self.reset()

    # -- state ------------------------------------------------------------------------------------
    def reset(self):
        self.est.reset()
        self.pose = self.pose0
        self.low_count = 0
        self.lost = False
        self.info_ref = None
        self.frames = 0
        self.last_flow_seconds = 0.0
        self.prev_gray = None
        self._prev_disp_px = np.zeros((self.mapping.n_vertices, 2))
        self._last_gray = None
        self._pose_step = None            # last frame-to-frame pose change (tx, ty, log s, roll)
        self._last_ok_pose = None
        # (v, 2) mm at residual_idx: what the last frame's displacements add to U a
        # (residual_motion; None: nothing, the frame was not used or the option is off)
        self.residual_mm = None
        self._shift = np.zeros(2 * N_ACTUATORS)
        self._U = self._U0
        if self._dU is not None:
            m = len(self._shift_cols)
            self._shift_info, self._shift_rhs = np.zeros((m, m)), np.zeros(m)
            self._set_shift(self._shift)

    # -- per-subject insertions ----------------------------------------------------------------------
    @property
    def insertion_shift(self) -> np.ndarray | None:
        """(36, 2) each muscle's calibrated insertion shift so far, as a fraction of its length
        in x and y (0 for the sphincters and the jaw); None without ``calibrate_insertions``."""
        return None if self._dU is None else self._shift.reshape(2, N_ACTUATORS).T.copy()

    @property
    def muscle_responses(self) -> np.ndarray:
        """(3n, 36) mm per unit actuation: the static responses ``U a`` uses (the shape keys) —
        the model's, moved by the calibrated insertion shifts."""
        return self._U

    def _recalibration(self, vertices, actuations, shifts) -> np.ndarray:
        """(T, len(vertices), 2) mm: how much the final calibration's ``U a`` (x, y) differs at
        ``vertices`` from each frame's, which used the insertion shifts of its time (``shifts``,
        (T, 36, 2))."""
        rows = (3 * np.asarray(vertices)[:, None] + np.arange(2)[None]).ravel()
        dU = self._dU[rows].reshape(len(vertices), 2, 2 * N_ACTUATORS)            # mm per unit shift
        then = np.asarray(shifts, dtype=np.float64).transpose(0, 2, 1).reshape(len(shifts), -1)
        ds = (self._shift[None] - then) * np.tile(np.asarray(actuations, dtype=np.float64), 2)
        return np.einsum("vck,tk->tvc", dU, ds)

    def recalibrated_landmarks(self, landmarks_px, actuations, poses, shifts, scale: float = 1.0):
        """(T, 14, 2) ``landmarks_px`` (reported frame by frame, each with the insertion shifts
        of its time, ``shifts`` (T, 36, 2)) moved to those of the final calibration
        (:attr:`insertion_shift`), so every frame's landmarks are the final shape keys' ``U a`` —
        as the .blend shows them.  ``poses`` (T, 4) as reported; ``scale``: px of the reported
        landmarks per px of this tracker (``1 / WorkingScale.s``).  A streaming caller of
        :meth:`step` gets each frame's landmarks with the calibration of its time; a conversion
        (``solver.pipeline.run_conversion``) moves them all to the final one with this."""
        from .pose import Pose
        out = np.array(landmarks_px, dtype=np.float64, copy=True)
        if self._dU is None:
            return out
        d_px = self._recalibration(self.lm_idx, actuations, shifts) @ self.L.T          # placement px
        for t, p in enumerate(poses):
            out[t] += scale * d_px[t] @ Pose(*p).matrix.T
        return out

    def recalibrated_residual(self, residual_mm, actuations, shifts):
        """(T, v, 2) ``residual_mm`` (each frame's :attr:`residual_mm`, reported against the
        shape keys of its time) against the final calibration's: ``U a`` plus it stays the
        displacement each frame reported at :attr:`residual_idx`."""
        out = np.array(residual_mm, dtype=np.float32, copy=True)
        if self._dU is not None:
            out -= self._recalibration(self.residual_idx, actuations, shifts).astype(np.float32)
        return out

    def _set_shift(self, shift: np.ndarray) -> None:
        from .physics import calibrated_responses
        self._shift = shift
        sx, sy = shift[:N_ACTUATORS], shift[N_ACTUATORS:]
        self._U = calibrated_responses(self.model, self.physics, self.insertion_shift)
        self.U_xy = self._U[self._allrows]
        self.est.set_feedforward_responses(
            self.rm.S + self._dS[:, :N_ACTUATORS] * sx + self._dS[:, N_ACTUATORS:] * sy)

    def _update_insertion_shift(self, a: np.ndarray) -> None:
        """Add this frame's measurement to the least-squares estimate of the insertion shifts s
        (beyond the thesis: §8.6 names its "generic muscles and attachments" as a limit of the
        model).

        With the actuations ``a`` held, the measured vertex motion ``y`` (placement px, the
        information ``Λm⁻¹`` of the flow mapped by 𝓜, robust weights) is modelled as
        ``(U + ∂U/∂s · s) a``: linear in s, with columns ``∂U_i/∂s · a_i``.  Normal equations are
        summed over the frames — each frame's residual is against the responses calibrated so far,
        so its columns times the current shift are added back: the equations stay in the shift from
        the generic face's insertions, whose fixed point is the true shift (without that term the
        frames after the first would pull the estimate to half of it or less); the posterior mean
        under the prior ``s ~ N(0, insertion_prior²)`` (measurement information divided by
        ``insertion_deflation``) is clipped to ±``insertion_limit``.  A muscle relaxing (a < 0)
        adds nothing: its insertion barely moves.
        """
        o = self.o
        cols = self._shift_cols
        act = np.maximum(np.tile(a, 2), 0.0)[cols]
        if not act.any():
            return
        mi = self.meas_idx
        r = self.last_measurement - (self.U_xy @ a).reshape(-1, 2)[mi] @ self.L.T     # px
        i11, i12, i22 = self._last_info_px
        if self._last_robust is not None:
            w = np.maximum(self._last_robust, 1e-6)
            i11, i12, i22 = i11 * w, i12 * w, i22 * w
        g0, g1 = self._dU_meas_px[:, 0] * act, self._dU_meas_px[:, 1] * act          # (v, m) px
        h0 = i11[:, None] * g0 + i12[:, None] * g1                                  # Λm⁻¹ G
        h1 = i12[:, None] * g0 + i22[:, None] * g1
        info = g0.T @ h0 + g1.T @ h1
        self._shift_info += info
        self._shift_rhs += h0.T @ r[:, 0] + h1.T @ r[:, 1] + info @ self._shift[cols]
        A = self._shift_info / o.insertion_deflation + np.eye(len(cols)) / o.insertion_prior ** 2
        shift = np.zeros(2 * N_ACTUATORS)
        shift[cols] = np.clip(np.linalg.solve(A, self._shift_rhs / o.insertion_deflation),
                              -o.insertion_limit, o.insertion_limit)
        self._set_shift(shift)

    @property
    def clipped_count(self) -> int:
        return self.est.clip_count

    def neutral_result(self) -> FrameResult:
        """The placement frame: actuations 0, pose identity (DESIGN.md)."""
        return self._result(np.zeros(N_ACTUATORS), 0.0, 1.0, True)

    # -- synthesis ----------------------------------------------------------------------------------
    def _disp_px(self, q: np.ndarray) -> np.ndarray:
        """(n, 2) placement-frame px displacement of ``u = Ψ q``."""
        return (self.Phi_xy @ q).reshape(-1, 2) @ self.L.T

    def _canvas_setup(self):
        """Per-placement constants of the synthesis canvas (computed once, reused every pass)."""
        import cv2
        m = self.mapping
        x0, y0, x1, y1 = self.canvas_box
        cw, ch = x1 - x0, y1 - y0
        self._cpx, self._cpy = m.pixels[:, 0] - x0, m.pixels[:, 1] - y0
        W = np.zeros((ch, cw), np.float32)
        W[self._cpy, self._cpx] = 1.0
        self._coutside = (W <= 0).astype(np.float32)[..., None]
        # The extension beyond the face edge is a wide, smooth normalised blur (σ ≥ 3 % of the
        # canvas): computed on a grid 4× coarser (16× fewer pixels, 4× narrower kernel) and
        # interpolated back — the blur's own width dwarfs the coarse grid's spacing.
        s = max(3.0, 0.03 * max(cw, ch))
        f = int(min(4, max(1, s // 2)))        # keeps the coarse grid's blur σ ≥ 2 px
        self._cf, self._cs = f, s / f
        self._csmall = (max(1, -(-cw // f)), max(1, -(-ch // f)))
        Ws = cv2.resize(W, self._csmall, interpolation=cv2.INTER_AREA) if f > 1 else W
        Wb = cv2.GaussianBlur(Ws, (0, 0), self._cs)
        self._cWb = Wb
        self._cfade = np.minimum(1.0, Wb * 4) / np.maximum(Wb, 1e-6)
        self._cB = m.B.tocsr().astype(np.float32)

    def _dense_field(self, disp_px: np.ndarray) -> np.ndarray:
        """Displacement image over the canvas box, smoothly extended beyond the face edge."""
        import cv2
        x0, y0, x1, y1 = self.canvas_box
        cw, ch = x1 - x0, y1 - y0
        D = np.zeros((ch, cw, 2), np.float32)
        D[self._cpy, self._cpx] = self._cB @ disp_px.astype(np.float32)
        # Outside the mask, a normalised blur carries the edge values outward (no tear at the rim).
        f = self._cf
        Ds = cv2.resize(D, self._csmall, interpolation=cv2.INTER_AREA) if f > 1 else D
        ext = cv2.GaussianBlur(Ds, (0, 0), self._cs) * self._cfade[..., None]
        if f > 1:
            ext = cv2.resize(ext, (cw, ch), interpolation=cv2.INTER_LINEAR)
        ext *= self._coutside         # D is 0 outside the face: ext·(1 − mask) + D
        ext += D
        return ext

    def synthesize(self, disp_px: np.ndarray, pose) -> np.ndarray:
        """The placement frame warped by the non-rigid ``disp_px`` then the rigid ``pose``.

        Output pixel ``q`` shows the placement pixel ``p`` with ``pose(p + d(p)) = q``: the
        similarity is inverted exactly, ``p + d(p) = pose⁻¹(q)`` by fixed-point iteration and,
        where the skin stretches, Newton steps (:meth:`_newton_inverse`; on a grid of
        ``warp_step`` px, the smooth displacement interpolated between its nodes), then the
        placement frame is resampled bicubically (§7.1).
        """
        import cv2
        x0, y0, x1, y1 = self.canvas_box
        D = self._dense_field(disp_px)
        bx0, by0, bx1, by1 = self.mapping.padded_box(self.o.pad + 0.05, pose)
        # Placement coordinates of the box pixels: the inverse similarity is affine, so the grid
        # is two broadcast float32 planes (no float64 (h, w, 2) grid and matrix product).
        c = np.asarray(pose.center, dtype=np.float64)
        Ai = np.linalg.inv(pose.matrix)
        b = c - Ai @ (c + np.array([pose.tx, pose.ty]))

        def placement_coords(xs, ys):
            # (a row plus a column, summed in float64 straight into the float32 plane: one
            # full-size pass instead of three and a cast)
            shape = (ys.shape[0], xs.shape[1])
            return tuple(np.add(A0 * xs, A1 * ys + c0, out=np.empty(shape, np.float32), casting="unsafe")
                         for A0, A1, c0 in ((Ai[0, 0], Ai[0, 1], b[0]), (Ai[1, 0], Ai[1, 1], b[1])))

        gs = max(1, int(self.o.warp_step))
        w, h = bx1 - bx0, by1 - by0
        extra = 1 if gs > 1 else 0             # one node beyond the box for the interpolation
        qx, qy = placement_coords(bx0 + gs * np.arange(-(-w // gs) + extra, dtype=np.float64)[None, :],
                                  by0 + gs * np.arange(-(-h // gs) + extra, dtype=np.float64)[:, None])
        px, py = qx, qy
        d = np.zeros(qx.shape + (2,), np.float32)
        d_prev = d
        for _ in range(self.o.warp_iterations):                 # solve p + D(p) = q
            d_prev = d
            d = cv2.remap(D, px - np.float32(x0), py - np.float32(y0), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            px, py = qx - d[..., 0], qy - d[..., 1]
        # (A fixed point whose last step moved no node by 0.02 px has converged: nothing for
        # Newton's steps to improve.)
        if self.o.warp_newton_iterations > 0 and float(np.abs(d - d_prev).max()) > 0.02:
            px, py = self._newton_inverse(D, qx, qy, px, py)
            d = np.stack([qx - px, qy - py], -1)
        if gs > 1:     # node i sits on pixel gs·i: dst(u, v) = src(u / gs, v / gs)
            d = cv2.warpAffine(d, np.array([[1.0 / gs, 0, 0], [0, 1.0 / gs, 0]]), (w, h),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
            qx, qy = placement_coords(np.arange(bx0, bx1, dtype=np.float64)[None, :],
                                      np.arange(by0, by1, dtype=np.float64)[:, None])
            px, py = qx - d[..., 0], qy - d[..., 1]
        out = self.ref.copy() if self._last_gray is None else self._last_gray.copy()
        box = cv2.remap(self.ref, px, py, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT101)
        out[by0:by1, bx0:bx1] = np.clip(box, 0.0, 1.0, out=box)   # bicubic overshoot stays valid
        return out

    def _newton_inverse(self, D, qx, qy, px, py):
        """Newton steps on ``p + D(p) = q`` from the fixed point ``(px, py)`` on the grid nodes where
        the warp stretches the skin (``det(I + ∇D) > warp_newton_stretch`` at the fixed point),
        kept where they leave a smaller residual.

        The fixed point ``p ← q − D(p)`` converges at the rate ``|∇D|``: slowly where the skin
        stretches towards 2×, not at all beyond (the skin above a lid under a lifted brow); there
        the synthesised frame showed the wrong skin, and the flow from it a motion that is not
        there.  Newton's method on ``I + ∇D`` converges where the map is locally invertible; where
        it compresses (squeezed lids, brows pulled together) it may fold, and several ``p`` solve
        the equation, so there the fixed point is kept.  The steps run only on the nodes the
        stretch selects, with ``∇D`` from central differences of ``D``.
        (The round trip's renderer solves the same equation everywhere, to 8 steps:
        :func:`solver.roundtrip.invert_displacement`.)  Steps are capped at 3 px.
        """
        import cv2
        x0, y0 = np.float32(self.canvas_box[0]), np.float32(self.canvas_box[1])
        half = np.array([[-0.5, 0.0, 0.5]], np.float32)             # central differences
        # ∇D as one 4-channel image [∂Dx/∂x, ∂Dy/∂x, ∂Dx/∂y, ∂Dy/∂y]: one remap samples all of it.
        J = cv2.merge([cv2.filter2D(D, -1, half), cv2.filter2D(D, -1, half.T)])

        def at(img, ax, ay):
            return cv2.remap(img, ax - x0, ay - y0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0)

        g = at(J, px, py)
        stretch = (1.0 + g[..., 0]) * (1.0 + g[..., 3]) - g[..., 2] * g[..., 1]
        sel = np.flatnonzero(stretch > self.o.warp_newton_stretch)
        if not len(sel):
            return px, py
        # The selected nodes as rows of at most 4096 (cv2.remap's maps are limited to 32767
        # columns), the last row padded with repeats.
        n = len(sel)
        width = min(n, 4096)
        idx = np.concatenate([sel, np.full(-n % width, sel[-1])])
        shape = (len(idx) // width, width)
        g = g.reshape(-1, 4)[idx].reshape(shape + (4,))
        q_x, q_y = qx.ravel()[idx].reshape(shape), qy.ravel()[idx].reshape(shape)
        f_x, f_y = px.ravel()[idx].reshape(shape), py.ravel()[idx].reshape(shape)

        def residual(ax, ay):
            d_ = at(D, ax, ay)
            return ax + d_[..., 0] - q_x, ay + d_[..., 1] - q_y

        one = np.float32(1.0)
        nx, ny = f_x, f_y
        for i in range(self.o.warp_newton_iterations):
            rx, ry = residual(nx, ny)
            if i:
                g = at(J, nx, ny)
            a, b = one + g[..., 0], g[..., 2]                          # I + ∇D = [[a, b], [c, e]]
            c, e = g[..., 1], one + g[..., 3]
            det = a * e - b * c
            det = np.where(np.abs(det) < 1e-3, np.copysign(np.float32(1e-3), det), det)
            sx, sy = (e * rx - b * ry) / det, (a * ry - c * rx) / det
            k = np.minimum(one, np.float32(3.0) / np.maximum(np.hypot(sx, sy), np.float32(1e-12)))
            nx, ny = nx - sx * k, ny - sy * k
        better = np.hypot(*residual(nx, ny)) < np.hypot(*residual(f_x, f_y))
        px, py = px.copy(), py.copy()
        px.ravel()[sel] = np.where(better, nx, f_x).ravel()[:n]
        py.ravel()[sel] = np.where(better, ny, f_y).ravel()[:n]
        return px, py

    def _predicted_pose(self):
        """The first pass's head pose: the last one advanced by its last change (constant velocity)."""
        if not self.o.pose_prediction or self._pose_step is None:
            return self.pose
        p, (dx, dy, dls, dr) = self.pose, self._pose_step
        v0 = max(float(self.o.pose_prediction_px), 1e-9)
        w = float(np.clip(np.hypot(dx, dy) / v0 - 1.0, 0.0, 1.0))
        if w == 0.0:
            return p
        return replace(p, tx=p.tx + w * dx, ty=p.ty + w * dy, scale=p.scale * float(np.exp(w * dls)),
                       roll_deg=p.roll_deg + w * dr)

    def _pose_at(self, pose, center):
        """``pose`` translated so the placement patch's centre lands on ``center`` (a search's
        find), and how far that moved it (px)."""
        shift = np.asarray(center, dtype=np.float64) - pose.apply(self.template_center)
        return replace(pose, tx=pose.tx + shift[0], ty=pose.ty + shift[1]), float(np.hypot(*shift))

    # -- search -------------------------------------------------------------------------------------
    def search(self, gray: np.ndarray):
        """Re-acquire the face: normalised cross-correlation with the placement-frame patch."""
        import cv2
        img = (gray * 255).astype(np.uint8)
        tpl = self.template
        s = self.pose.scale
        if abs(s - 1.0) > 0.02:
            tpl = cv2.resize(tpl, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        if tpl.shape[0] >= img.shape[0] or tpl.shape[1] >= img.shape[1]:
            return None, 0.0
        # Coarse search at half resolution, refined at full resolution around the best match.
        small = cv2.matchTemplate(cv2.pyrDown(img), cv2.pyrDown(tpl), cv2.TM_CCOEFF_NORMED)
        _, score, _, loc = cv2.minMaxLoc(small)
        cx, cy = 2 * loc[0], 2 * loc[1]
        r = 6
        th, tw = tpl.shape
        ya, yb = max(0, cy - r), min(img.shape[0], cy + r + th)
        xa, xb = max(0, cx - r), min(img.shape[1], cx + r + tw)
        fine = cv2.matchTemplate(img[ya:yb, xa:xb], tpl, cv2.TM_CCOEFF_NORMED)
        _, score, _, loc = cv2.minMaxLoc(fine)
        center = np.array([xa + loc[0] + (tw - 1) / 2.0, ya + loc[1] + (th - 1) / 2.0])
        return center, float(score)

    # -- one frame ----------------------------------------------------------------------------------
    def _measure(self, g, base_disp, base_pose, flow=None, cov=None, fit_pose=True) -> dict:
        """One measurement through 𝓜 around the base transform ``T(p) = pose(p + d(p))``.

        Without ``flow``: the placement frame synthesised under ``T`` and the flow from it to
        ``g`` in the face box (the residual motion).  With ``flow`` (prev → current): ``T`` is
        the previous frame's estimate.  Returns the vertex measurement ``y`` (mm), its
        information ``W3``, the rigid pose of the fixed nodes (``fit_pose=False``: ``base_pose``
        itself, as the report pass of ``residual_pass`` keeps the frame's pose) and the
        photometric agreement.
        """
        from .mapping import map_motion
        from .pose import PoseError, fit_similarity
        m = self.mapping
        synth = None
        if flow is None:
            t0 = time.perf_counter()
            synth = self.synthesize(base_disp, base_pose)
            roi = m.padded_box(self.o.pad, base_pose)
            flow, cov = self._flow(synth, g, self.o.flow_levels, roi=roi, **self.o.flow_options)
            self.last_flow_seconds += time.perf_counter() - t0
        # Photometric check: is the face where the model says it is?  Normalised correlation of
        # the synthesised face with the frame over the face box (≈ 0 for a cover or noise).
        if synth is not None:
            bx0, by0, bx1, by1 = m.padded_box(0.0, base_pose)
            a_, b_ = synth[by0:by1, bx0:bx1].ravel(), g[by0:by1, bx0:bx1].ravel()
            a_, b_ = a_ - a_.mean(), b_ - b_.mean()
            ncc = float(a_ @ b_ / max(np.sqrt((a_ @ a_) * (b_ @ b_)), 1e-12))
        else:
            ncc = 1.0
        lo_, hi_ = self.o.ncc_range
        photometric = float(np.clip((ncc - lo_) / (hi_ - lo_), 0.0, 1.0))
        # Pull the flow back onto the face pixels through the base transform.
        ms = self.meas_map
        pts = base_pose.apply(ms.pixels + ms.B @ base_disp).astype(np.float32)
        fl = _sample_at(flow, pts, 0)
        cv_ = _sample_at(cov, pts, (1e4, 0, 1e4, 0))
        mm = map_motion(ms, fl.astype(np.float64), cv_.astype(np.float64))
        # Current positions (frame px) of the vertices under the base transform plus residual flow.
        cur = base_pose.apply(m.vertex_px + base_disp) + mm.vertex_flow
        Winfo = mm.vertex_info
        # Rigid pose from the fixed nodes (they carry no non-rigid motion), unless it is given.
        fi = self.fixed_idx
        new_pose = base_pose
        if fit_pose:
            try:
                new_pose, _ = fit_similarity(m.vertex_px[fi], cur[fi], center=base_pose.center,
                                             info=Winfo[fi])
            except PoseError:
                pass
        # Non-rigid measurement in the placement frame (px) → model frame (mm).
        mi = self.meas_idx
        e_px = new_pose.inverse_apply(cur[mi]) - m.vertex_px[mi]
        y = (e_px @ self.L_inv.T).ravel()
        self.last_measurement = e_px          # (v, 2) placement px, for diagnostics
        Mlin = new_pose.matrix @ self.L                           # mm → frame px
        a_, b_, c_ = self._with_model_floor(Winfo[mi])
        fr = self._residual_fixed
        self._last_fixed = None if not len(fr) else (
            new_pose.inverse_apply(cur[fr]) - m.vertex_px[fr], self._with_model_floor(Winfo[fr]))
        # (A L)ᵀ Λm⁻¹ (A L) per vertex, A L = [[p, q], [r, t]].
        (p_, q_), (r_, t_) = Mlin
        W3 = np.stack([p_ * p_ * a_ + 2 * p_ * r_ * b_ + r_ * r_ * c_,
                       p_ * q_ * a_ + (p_ * t_ + r_ * q_) * b_ + r_ * t_ * c_,
                       q_ * q_ * a_ + 2 * q_ * t_ * b_ + t_ * t_ * c_], 1)
        # The per-vertex information the filter uses (trace, placement px⁻²): bounded by the model
        # floor, so a frame identical to the synthesis (a duplicated frame, a noise-free render)
        # cannot set an unreachable reference for the confidence's coverage.
        info = a_ + c_
        self.last_measurement_info = info     # (v,) its information (trace, px⁻²), diagnostics
        self._last_info_px = (a_, b_, c_)     # Λm⁻¹ per vertex (placement px⁻²), for residual_motion
        return {"y": y, "W3": W3, "Mlin": Mlin, "pose": new_pose, "photometric": photometric,
                "info": info}

    def _with_model_floor(self, info):
        """(a, b, c) of Λm⁻¹ = (𝓜 Λv(t) + σ_model² I)⁻¹ from the mapped information ``info``
        (v, 3): a floor for what no flow covariance knows about — the generic face's own error
        (shape, muscles) and the synthesis warp's interpolation.  (Closed-form symmetric 2×2
        inverses, (a, b, c) = [[a, b], [b, c]].)"""
        a_, b_, c_ = info[:, 0], info[:, 1], info[:, 2]
        if self.o.model_sigma_px > 0:
            s2 = self.o.model_sigma_px ** 2
            det = np.maximum(a_ * c_ - b_ * b_, 1e-24)
            va, vb, vc = c_ / det + s2, -b_ / det, a_ / det + s2          # Λm = W⁻¹ + σ² I
            det = va * vc - vb * vb
            a_, b_, c_ = vc / det, -vb / det, va / det
        return a_, b_, c_

    def step(self, gray, flow=None, cov=None) -> FrameResult:
        """Analyse the next frame (Figure 5-11: predict, measure through 𝓜, correct, control)."""
        g = _as_gray_float(gray, self.ref.shape)
        self._last_gray = g
        self.frames += 1
        self.last_measurement = None          # (set by _measure; stays None while searching)
        self.residual_mm = None               # (set after a used frame's control, residual_motion)
        k = self.rm.k
        m = self.mapping
        est = self.est
        if self.lost:
            center, score = self.search(g)
            if center is None or score < self.o.search_threshold:
                # Still gone: hold the estimate (no flow, no correction) until the face is found.
                self.last_flow_seconds = 0.0
                est.predict()
                est.x[k:] = 0.0
                est.a, est._a_raw = est.control(est.x)
                est.advance_model()
                return self._result(est.a, 0.0, 0.0, False)
            self.pose, _ = self._pose_at(self.pose, center)
            est.P = est.P + 4.0 * est.Qp          # re-open the filter after the gap
        est.predict()
        x_prior, P_prior = est.x.copy(), est.P.copy()
        given = flow is not None
        if given:
            flow = np.asarray(flow, np.float32)
            cov = np.asarray(cov, np.float32)
            if flow.shape != g.shape + (2,) or cov.shape != g.shape + (3,):
                raise EstimationError(f"flow/cov must be {g.shape + (2,)}/{g.shape + (3,)}, got "
                                      f"{flow.shape}/{cov.shape}")
        self.last_flow_seconds = 0.0
        self.last_steps_px = []           # how far each pass moved the estimate (diagnostics)
        base_pose = self.pose if given else self._predicted_pose()
        base_disp = self._prev_disp_px if given else self._disp_px(est.x[:k])
        a = self._analyse_frame(g, base_pose, base_disp, x_prior, P_prior, flow, cov)
        if a["confidence"] < self.o.confidence_threshold and not given and self.o.search_on_failure:
            # A jump the flow's pyramid cannot span (a fast head turn, a cut back to the face):
            # look for the face by correlation at once and, if it is elsewhere, measure again
            # from there in this same frame instead of holding for lost_after frames.
            center, score = self.search(g)
            if center is not None and score >= self.o.search_threshold:
                found, shift_px = self._pose_at(base_pose, center)
                if shift_px > self.o.search_min_shift_px:
                    first = a, est.x.copy(), est.P.copy(), self._measurement_state()
                    a = self._analyse_frame(g, found, base_disp, x_prior, P_prior, flow, cov)
                    if a["confidence"] <= first[0]["confidence"]:
                        a, est.x, est.P, kept = first
                        self._measurement_state(kept)
        new_pose, confidence, innovation = a["pose"], a["confidence"], a["innovation"]
        success = confidence >= self.o.confidence_threshold
        if success:
            last = self._last_ok_pose
            self._pose_step = None if last is None else (
                new_pose.tx - last.tx, new_pose.ty - last.ty, float(np.log(new_pose.scale / last.scale)),
                new_pose.roll_deg - last.roll_deg)
            self._last_ok_pose = new_pose
            self.pose = new_pose
            self.low_count = 0
            self.lost = False
            self.info_ref = 0.95 * self.info_ref + 0.05 * a["info_total"]
        else:
            # Hold: undo the correction; stop the held estimate (and the head) from coasting on
            # its velocity.
            self._pose_step = self._last_ok_pose = None
            est.x, est.P = x_prior, P_prior
            est.x[k:] = 0.0
            self.low_count += 1
            if self.low_count >= self.o.lost_after:
                self.lost = True
        est.a, est._a_raw = est.control(est.x)
        est.advance_model()
        self._prev_disp_px = self._disp_px(est.x[:k])
        if success and self._dU is not None and self.last_measurement is not None:
            self._update_insertion_shift(est.a)
        if success and self.o.residual_motion and self.last_measurement is not None:
            if self.o.residual_pass and not given:
                self._measure_around_observed(g, est.a)
            self.residual_mm = self.residual_motion(est.a) @ self.L_inv.T
        return self._result(est.a, innovation, confidence, success)

    def _measure_around_observed(self, g, a):
        """``residual_pass``: measure the frame again around the displacements it would report
        (``U a`` plus :meth:`residual_motion`'s share) at the frame's pose, for the share alone
        (the robust correction's weights are kept: a vertex it rejected stays rejected)."""
        disp = (self.U_xy @ a).reshape(-1, 2) @ self.L.T
        disp[self.residual_idx] += self.residual_motion(a)
        self._measure(g, disp, self.pose, fit_pose=False)

    def _measurement_state(self, restore=None):
        """The last measurement as :meth:`residual_motion` reads it (get, or set from ``restore``)."""
        names = ("last_measurement", "last_measurement_info", "_last_info_px", "_last_robust",
                 "_last_fixed")
        if restore is None:
            return tuple(getattr(self, n, None) for n in names)
        for n, v in zip(names, restore):
            setattr(self, n, v)

    def residual_motion(self, a: np.ndarray) -> np.ndarray:
        """(v, 2) placement px at :attr:`residual_idx` (the measured vertices, then the fixed
        nodes): the posterior share of the last measurement's vertex motion (§5.3's fine level,
        mapped by 𝓜) that the muscles' response ``U a`` does not explain.

        The generic face is not the face in the video, so its 36 static responses leave a residual
        ``r = y − U a`` that is partly the face's own motion and partly the flow's error.  Taking
        ``U a`` as a prior on the vertex's motion with isotropic variance ``σu²`` and the
        measurement ``y`` with its covariance ``Λm`` (the flow's, mapped by 𝓜, with the model
        floor; divided by the robust correction's weight), the posterior mean is
        ``U a + σu² (σu² I + Λm)⁻¹ r``.  ``σu²`` is the frame's own mean squared residual per
        component (robust-weighted) in the region windows around the vertex, weighted as §5.3's
        coarse level spreads the region motions (``residual_variance``): small where the muscles
        explain the motion (the generic face itself in a video), so the report stays ``U a``; as
        large as the local mismatch otherwise.  At the fixed nodes (``residual_on_fixed``) the
        prior is the pose alone and ``σu²`` the free vertices' around them.
        """
        mi = self.meas_idx
        disp = (self.U_xy @ a).reshape(-1, 2)[mi] @ self.L.T
        r = self.last_measurement - disp
        a_, b_, c_ = self._last_info_px
        w = np.ones(len(mi)) if self._last_robust is None else np.maximum(self._last_robust, 1e-6)
        wr2 = w * (r * r).sum(1)
        # σu² per vertex from the region windows' sums (each window summed once, spread twice)
        frame = self.o.residual_variance == "frame"
        region_wr2, region_w = (wr2.sum(), w.sum()) if frame else (self._region_sum @ wr2, self._region_sum @ w)

        def sigma_u2(spread):
            if frame:
                return np.full(len(spread), region_wr2 / max(2.0 * region_w, 1e-300))
            return (spread @ region_wr2) / np.maximum(2.0 * (spread @ region_w), 1e-300)

        share = self._posterior_share(r, sigma_u2(self._region_spread), w, a_, b_, c_)
        if self._last_fixed is None:
            return np.concatenate([share, np.zeros((len(self._residual_fixed), 2))])
        # The fixed nodes: prior U a = 0 (the pose), σu² from the free vertices' residual in the
        # windows around them, the Huber weight the correction would give their residual.
        rf, (fa, fb, fc) = self._last_fixed
        su2_f = sigma_u2(self._fixed_spread)
        wf = np.minimum(1.0, self.o.huber_px / np.maximum(np.hypot(rf[:, 0], rf[:, 1]), 1e-9))
        return np.concatenate([share, self._posterior_share(rf, su2_f, wf, fa, fb, fc)])

    @staticmethod
    def _posterior_share(r, su2, w, a_, b_, c_):
        """(v, 2) ``σu² (σu² I + Λm)⁻¹ r`` with ``Λm = (Λm⁻¹)⁻¹ / w`` (closed-form 2×2)."""
        if not (su2 > 0.0).any():
            return np.zeros_like(r)
        det = np.maximum(a_ * c_ - b_ * b_, 1e-24)
        la, lb, lc = c_ / det / w + su2, -b_ / det / w, a_ / det / w + su2
        det = la * lc - lb * lb
        rx, ry = r[:, 0], r[:, 1]
        return su2[:, None] * np.stack([(lc * rx - lb * ry) / det, (la * ry - lb * rx) / det], 1)

    def _analyse_frame(self, g, base_pose, base_disp, x_prior, P_prior, flow, cov) -> dict:
        """The passes of one frame from the prior, starting at ``base_pose``/``base_disp``, and the
        confidence of the result (``est.x, est.P`` hold the posterior)."""
        k = self.rm.k
        est = self.est
        given = flow is not None
        # Iterated (Gauss–Newton) analysis by synthesis: each pass re-synthesises the placement
        # frame with the latest estimate, measures the residual flow and re-does the correction
        # from the prior (an iterated Kalman update: the information is counted once).  Strongly
        # local motions (a corrugator pulling the brows together) are under-estimated by any
        # windowed flow in one pass; the residual shrinks with every pass.
        n_pass = 1 if given else max(1, self.o.iterations)
        for it in range(n_pass):
            ms = self._measure(g, base_disp, base_pose, flow, cov)
            self._last_robust = None       # IRLS weights of this pass's correction (None: all 1)
            est.x, est.P = x_prior.copy(), P_prior.copy()
            y, W3, Mlin, new_pose = ms["y"], ms["W3"], ms["Mlin"], ms["pose"]
            nu, _ = est.correct(self.Cq, y, W3)
            # Robust correction (IRLS, Huber): vertices the corrected model cannot explain (an
            # eye closing over its iris, teeth appearing, a local flow failure) are down-weighted
            # and the correction is redone from the prior, so they do not bend the whole face.
            for _ in range(self.o.robust_passes):
                r = (y - self.Cq @ est.x[:k]).reshape(-1, 2)
                rpx = np.hypot(*(r @ Mlin.T).T)
                wr = np.minimum(1.0, self.o.huber_px / np.maximum(rpx, 1e-9))
                if np.all(wr > 0.999):
                    break
                est.correct_reweighted(wr)      # = correct(Cq, y, W3·wr) from the prior
                self._last_robust = wr
            if ms["photometric"] <= 0.0:
                break                      # nothing face-like there: do not iterate on garbage
            new_disp = self._disp_px(est.x[:k])
            step_px = float(np.sqrt(np.mean(np.sum((new_disp - base_disp) ** 2, 1))))
            step_px = max(step_px, float(np.abs(np.array(new_pose.as_tuple()[:2]) -
                                                np.array(base_pose.as_tuple()[:2])).max()))
            base_pose, base_disp = new_pose, new_disp
            self.last_steps_px.append(step_px)
            if step_px < self.o.iteration_tol_px:
                break                      # converged: another pass would not move the estimate
        photometric, wsum = ms["photometric"], ms["info"]
        # Innovation against the prior (the first linearisation), residual against the posterior.
        nu = (y - self.Cq @ x_prior[:k])
        nu_px = np.hypot(*(nu.reshape(-1, 2) @ Mlin.T).T)
        res = (y - self.Cq @ est.x[:k]).reshape(-1, 2)
        res_px = np.hypot(*(res @ Mlin.T).T)
        # Confidence: information coverage × information-weighted fraction of vertices the
        # corrected model explains (posterior residual within the gate).  A covered face gives
        # little information or flow no face shape can explain; a fast expression gives a large
        # innovation but a small residual, so it is not mistaken for a loss.
        info_total = float(wsum.sum())
        inlier = float((wsum * (res_px < self.o.inlier_px)).sum() / max(info_total, 1e-300))
        if self.info_ref is None:
            self.info_ref = info_total
        coverage = min(1.0, info_total / max(self.info_ref, 1e-300))
        confidence = float(np.clip(inlier * np.sqrt(coverage) * photometric, 0.0, 1.0))
        innovation = float(np.sqrt(np.mean(nu_px ** 2))) if len(nu_px) else 0.0
        return {"pose": new_pose, "confidence": confidence, "innovation": innovation,
                "info_total": info_total}

    def _result(self, a, innovation, confidence, success) -> FrameResult:
        n = self.mapping.n_vertices
        disp = (self._U @ a).reshape(n, 3)
        # The landmarks are the synthesised face's (U a): the .blend's shape keys must put them
        # where the CSV says (issue 6); the displacements add the observed residual.
        lm = self.mapping.vertex_px[self.lm_idx] + disp[self.lm_idx, :2] @ self.L.T
        if self.residual_mm is not None:
            disp[self.residual_idx, :2] += self.residual_mm
        return FrameResult(actuations=np.array(a, dtype=np.float64),
                           modal=self.rm.to_modes @ self.est.x[:self.rm.k],
                           displacements=disp, landmarks_px=self.pose.apply(lm),
                           pose=self.pose.as_tuple(), innovation=innovation,
                           confidence=confidence, success=bool(success),
                           insertion_shift=self.insertion_shift)


# ------------------------------------------------------------------------------------------------
# Working resolution: large faces are analysed on a downscaled copy of the frames
# ------------------------------------------------------------------------------------------------
class WorkingScale:
    """The frames as the tracker sees them: scaled by ``s ≤ 1`` so the face's larger side is at
    most ``max_face_px`` (``None``: never scaled).

    The mesh has 1228 vertices (about 6 px apart on a 200 px face): a larger image of the face
    holds finer texture than any vertex can use, while every per-pixel stage (synthesis, flow,
    𝓜) grows with its area.  ``cv2.resize`` with ``fx = fy = s`` maps frame pixel ``p`` to
    ``s·p + o`` with ``o = (s − 1)/2`` (pixel centres), an isotropic similarity: the placement,
    poses and landmarks convert exactly, and :meth:`result` reports in the video's pixels.
    """

    def __init__(self, placement, max_face_px: float | None):
        P = np.asarray(placement.project(placement.vertices))
        size = float((P.max(0) - P.min(0)).max())
        s = 1.0 if not max_face_px or size <= float(max_face_px) else float(max_face_px) / size
        self.s, self.o = s, 0.5 * (s - 1.0)
        self.face_px = size               # the face's larger side in the video's pixels
        self.original = placement
        if s == 1.0:
            self.placement = placement
        else:
            w, h = placement.image_size
            self.placement = replace(
                placement, image_size=(int(round(w * s)), int(round(h * s))), scale=placement.scale * s,
                translation=s * np.asarray(placement.translation, dtype=np.float64) + self.o,
                landmarks_px={k: tuple(s * np.asarray(v, dtype=np.float64) + self.o)
                              for k, v in placement.landmarks_px.items()})

    def frame(self, gray: np.ndarray) -> np.ndarray:
        """A video frame at the working resolution (area-averaged)."""
        gray = check_frame(gray)
        if self.s == 1.0:
            return gray
        import cv2
        out = cv2.resize(gray, None, fx=self.s, fy=self.s, interpolation=cv2.INTER_AREA)
        w, h = self.placement.image_size
        if out.shape[:2] != (h, w):
            raise EstimationError(f"frame is {gray.shape[1]}x{gray.shape[0]} but the placement frame was "
                                  f"{self.original.image_size[0]}x{self.original.image_size[1]}")
        return out

    def result(self, r: FrameResult) -> FrameResult:
        """``r`` in the video's pixels (landmarks, pose translation, innovation)."""
        if self.s == 1.0:
            return r
        tx, ty, scale, roll = r.pose
        return replace(r, landmarks_px=(np.asarray(r.landmarks_px) - self.o) / self.s,
                       pose=(tx / self.s, ty / self.s, scale, roll), innovation=r.innovation / self.s)
