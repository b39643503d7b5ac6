"""The physical face: FEM skin + muscles + modal basis + dynamics, built once and disk-cached.

Thesis §4.2–4.3 (Eq. 4.1–4.4: M ü + D u̇ + K u = R, R = P a), §6.1.1 (modal analysis
K Φ = M Φ Ω², Eq. 6.4; load basis Φp = K Φ Ω⁻², Eq. 6.6) and §5.4 (the dynamics the estimator and
controller run on).  ``face_physics(model)`` is the single entry point; the result is cached on disk
(``solver.cache``) under a key of the model hash, the materials, the muscle table, ``k_modes`` and
:data:`CODE_VERSION`.

Stiffness ``K`` = triangle shell (``fem``) + the sub-dermal foundation tying the skin to the skull;
``M`` the consistent mass; ``D = α M + β K`` (Eq. 4.4 with damping density κ = ρα plus stiffness
damping), α, β chosen so the lowest free mode and mode ``k_modes`` are critically damped
(``materials``).  All three are full 3n×3n; ``free`` lists the DOFs left after removing the fixed
nodes (Dirichlet constraints by elimination).  Modes are M-orthonormal and zero on fixed DOFs.

Dynamics (:func:`simulate`): Eq. 4.1 with the actuations held constant over each frame interval
(zero-order hold).  ``method="modal"`` integrates each retained mode exactly (matrix exponential of
its 2×2 system — unconditionally stable at any frame rate) and adds the quasi-static response of the
truncated modes, so a held actuation converges to exactly U a; ``method="newmark"`` integrates the
full free-DOF system with Newmark's average-acceleration rule (unconditionally stable, second order).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import fem, muscles
from .actuators import ACTUATION_UNIT_MM, ACTUATOR_IDS, JAW_UNIT_DEG, N_ACTUATORS
from .cache import cache_dir, cached, content_hash
from .materials import DEFAULT_SKIN, SkinMaterial

#: Bump when anything here, in ``fem``, ``muscles`` or ``materials`` changes the cached numbers.
CODE_VERSION = "physics-4"
CACHE_KIND = "physics"


class PhysicsError(RuntimeError):
    """The physics of a face model could not be built (singular stiffness, eigen solver failure)."""


@dataclass
class CoarsePhysics:
    """The same physics on the coarse (region-centroid) mesh, §4.3 "Coarse mesh".

    Node i is region i (``REGION_NAMES`` order), represented by its *master* fine vertex (the one
    nearest the region centroid).  The coarse→fine interpolation N is the fine skin's own static
    shape function for a unit motion of each master (Guyan / static condensation), and the coarse
    matrices are the Galerkin reductions ``K_c = NᵀKN``, ``M_c = NᵀMN``, ``D_c = NᵀDN``,
    ``P_c = NᵀP`` — the coarse FEM that is variationally consistent with the fine one.  (A shell FEM
    built directly on the ~140 centroid triangles with barycentric interpolation is far stiffer and
    misses the lips' and chin's low modes: see :func:`coarse_shell` and the precompute benchmark.)
    """

    K: sp.csr_matrix
    M: sp.csr_matrix
    D: sp.csr_matrix
    free: np.ndarray
    P: np.ndarray                 # (3n_c,36) = Nᵀ P_fine (virtual work)
    U: np.ndarray                 # (3n_c,36) = K_c⁻¹ P_c
    modes: np.ndarray             # (3n_c,k_c) M-orthonormal
    omega2: np.ndarray
    modal_damping: np.ndarray
    interpolation: sp.csr_matrix  # (3n × 3n_c) coarse → fine (elastic / Guyan shape functions)
    nodes: np.ndarray             # (n_c,3) the master vertices' positions (≈ region centroids)
    triangles: np.ndarray         # (m_c,3) model.coarse_triangles (topology for drawing/mapping)
    fixed: np.ndarray             # (n_c,) bool — masters that are fixed fine vertices
    masters: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (n_c,) fine vertex ids


@dataclass
class FacePhysics:
    """Contract of team_brief.md (fields up to ``coarse``) plus a few extras."""

    model_hash: str
    K: sp.csr_matrix
    M: sp.csr_matrix
    D: sp.csr_matrix
    free: np.ndarray
    P: np.ndarray
    U: np.ndarray
    modes: np.ndarray
    omega2: np.ndarray
    modal_damping: np.ndarray
    coarse: CoarsePhysics
    alpha: float = 0.0            # D = alpha M + beta K  (1/s, s)
    beta: float = 0.0
    thickness: np.ndarray = field(default_factory=lambda: np.zeros(0))   # (m,) mm per triangle
    force_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (36,) raw-pattern scale
    contact_pairs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (36,)
    dropped_triangles: int = 0
    build_seconds: float = 0.0
    from_cache: bool = False
    cache_key: str = ""

    @property
    def n_nodes(self) -> int:
        return self.K.shape[0] // 3

    @property
    def k_modes(self) -> int:
        return self.modes.shape[1]

    def load_basis(self) -> np.ndarray:
        """Φp = K Φ Ω⁻² (Eq. 6.6) on the free DOFs (zero rows on fixed DOFs, where K Φ would be the
        support reactions); equals M Φ there for M-orthonormal modes."""
        out = np.zeros_like(self.modes)
        out[self.free] = np.asarray(self.K @ self.modes)[self.free] / self.omega2[None, :]
        return out

    def modal_loads(self, k: int | None = None) -> np.ndarray:
        """(k,36) generalised muscle loads Φᵀ P (Eq. 6.2 in modal coordinates)."""
        return self.modes[:, :k].T @ self.P

    def ritz_basis(self, k: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Load-dependent Ritz basis (Wilson, Yuan & Dickens 1982): Rayleigh–Ritz of (K, M) on
        span[Φ_k, U].  Returns (Ψ (3n,r), ω² (r,), 2ζω (r,)); Ψ is M-orthonormal, K-orthogonal, its
        lowest pairs approximate the true modes, and every muscle response is exactly representable
        (Ψ Ω⁻² Ψᵀ P = U) — unlike the first 80 eigenmodes, which hold little of the stiff upper
        face's responses (see ``energy_fractions``).  A reduced filter/controller state on Ψ keeps
        the static muscle shapes exact."""
        X = np.c_[self.modes[:, :k], self.U][self.free]
        Mf = self.M[self.free][:, self.free]
        Kf = self.K[self.free][:, self.free]
        Mr = X.T @ np.asarray(Mf @ X)
        lam, Q = np.linalg.eigh(0.5 * (Mr + Mr.T))
        keep = lam > 1e-12 * lam.max()
        B = X @ (Q[:, keep] / np.sqrt(lam[keep]))            # M-orthonormal basis of the span
        Kr = B.T @ np.asarray(Kf @ B)
        w2, Y = np.linalg.eigh(0.5 * (Kr + Kr.T))
        Psi = np.zeros((self.K.shape[0], len(w2)))
        Psi[self.free] = B @ Y
        return Psi, w2, self.alpha + self.beta * w2

    def energy_fractions(self, k: int | None = None) -> np.ndarray:
        """(36,) fraction of each response's strain energy ½ Uᵀ K U captured by the first k modes."""
        return modal_energy_fractions(self.K, self.M, self.modes[:, :k], self.omega2[:k], self.U)


# --- building blocks -----------------------------------------------------------------------------
def _valid_triangles(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Triangles with a non-degenerate area (a degenerate one carries no stiffness; dropping it is
    the correct limit and keeps the FEM regular)."""
    P = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles)]
    a2 = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    e2 = np.max(np.sum((P[:, [1, 2, 0]] - P) ** 2, axis=2), axis=1)
    return a2 > 1e-8 * e2


def _shell(vertices, triangles, thickness, material: SkinMaterial, foundation_t=None):
    E = material.effective_modulus(thickness)
    S = fem.shell_matrices(vertices, triangles, E=E, nu=material.nu, t=thickness, rho=material.rho)
    Kf = None
    if material.foundation:
        n = len(vertices)
        tv = material.vertex_thickness(triangles, thickness, n) if foundation_t is None else foundation_t
        kn, kt = material.foundation_stiffness(tv)
        Kf = fem.elastic_foundation(vertices, triangles, kn, kt)
    K = S.K if Kf is None else (S.K + Kf).tocsr()
    return K, S.M, Kf


def modal_analysis(K: sp.spmatrix, M: sp.spmatrix, free: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """First k eigenpairs of K Φ = M Φ Ω² (Eq. 6.4) on the free DOFs: (omega2 (k,), modes (3n,k)),
    modes M-orthonormal and zero on fixed DOFs.  Shift-invert about 0 (``eigsh(sigma=0)``), then
    one Rayleigh–Ritz refinement on K⁻¹MΦ so the residual is at round-off level."""
    n = K.shape[0]
    Kff = sp.csr_matrix(K)[free][:, free].tocsc()
    Mff = sp.csr_matrix(M)[free][:, free].tocsc()
    nf = len(free)
    if k >= nf - 1:
        w, V = sla.eigh(Kff.toarray(), Mff.toarray(), subset_by_index=[0, min(k, nf) - 1])
    else:
        try:
            lu = spla.splu(Kff)
        except RuntimeError as exc:          # "Factor is exactly singular"
            raise PhysicsError("stiffness on the free DOFs is singular: the fixed nodes and the "
                               "foundation do not remove all rigid motions") from exc
        OPinv = spla.LinearOperator((nf, nf), matvec=lu.solve, dtype=np.float64)
        v0 = np.random.default_rng(0).standard_normal(nf)     # deterministic start: reproducible
        w, V = spla.eigsh(Kff, k=k, M=Mff, sigma=0.0, which="LM", OPinv=OPinv, tol=0.0, v0=v0)
        # refinement: one inverse-iteration step + Rayleigh-Ritz in the k-dim subspace
        X = lu.solve(np.asarray(Mff @ V))
        Kr, Mr = X.T @ (Kff @ X), X.T @ (Mff @ X)
        w, Y = sla.eigh(0.5 * (Kr + Kr.T), 0.5 * (Mr + Mr.T))
        V = X @ Y
    order = np.argsort(w)
    w, V = w[order], V[:, order]
    if not w[0] > 1e-8 * abs(w[-1]):
        raise PhysicsError(f"stiffness on the free DOFs is not positive definite (min eigenvalue {w.min():.3g});"
                           " the fixed nodes do not remove all rigid motions")
    # M-normalise and fix the sign (largest component positive) so caches are reproducible
    V = V / np.sqrt(np.einsum("ij,ij->j", V, np.asarray(Mff @ V)))[None, :]
    sign = np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(V.shape[1])])
    V = V * sign[None, :]
    modes = np.zeros((n, V.shape[1]))
    modes[free] = V
    return w, modes


def modal_energy_fractions(K, M, modes, omega2, U) -> np.ndarray:
    """Share of ½uᵀKu captured by the modes: Σ ω_i² (φ_iᵀ M u)² / uᵀ K u, per column of U."""
    q = modes.T @ np.asarray(M @ U)
    total = np.einsum("ij,ij->j", U, np.asarray(K @ U))
    return (omega2[:, None] * q**2).sum(axis=0) / np.maximum(total, 1e-300)


def _csr_pack(prefix: str, A: sp.spmatrix) -> dict:
    A = sp.csr_matrix(A)
    return {f"{prefix}_data": A.data, f"{prefix}_indices": A.indices, f"{prefix}_indptr": A.indptr,
            f"{prefix}_shape": np.array(A.shape)}


def _csr_unpack(d: dict, prefix: str) -> sp.csr_matrix:
    return sp.csr_matrix((d[f"{prefix}_data"], d[f"{prefix}_indices"], d[f"{prefix}_indptr"]),
                         shape=tuple(int(s) for s in d[f"{prefix}_shape"]))


def coarse_masters(model) -> np.ndarray:
    """(80,) for each region the fine vertex nearest its centroid (the coarse node's position)."""
    V = np.asarray(model.vertices, dtype=np.float64)
    reg = np.asarray(model.vertex_region, dtype=np.int64)
    cn = np.asarray(model.coarse_nodes, dtype=np.float64)
    d = np.linalg.norm(V[:, None, :] - cn[None, :, :], axis=2)              # (n, 80)
    d = np.where(reg[:, None] == np.arange(len(cn))[None, :], d, np.inf)
    if np.any(~np.isfinite(d.min(axis=0))):
        empty = np.flatnonzero(~np.isfinite(d.min(axis=0)))
        raise PhysicsError(f"region(s) {empty.tolist()} have no fine vertex; no coarse node for them")
    return np.argmin(d, axis=0)


def build_coarse(model, K, M, free, P, alpha: float, beta: float, k_modes: int) -> CoarsePhysics:
    """The Galerkin-reduced coarse level on the 80 region nodes (see :class:`CoarsePhysics`)."""
    masters = coarse_masters(model)
    mdofs = (3 * masters[:, None] + np.arange(3)).ravel()
    Nd = fem.static_condensation_basis(K, free, mdofs)
    Kc = Nd.T @ np.asarray(K @ Nd)
    Mc = Nd.T @ np.asarray(M @ Nd)
    Kc, Mc = 0.5 * (Kc + Kc.T), 0.5 * (Mc + Mc.T)
    fixed_c = np.asarray(model.fixed, dtype=bool)[masters]
    free_c = fem.free_dofs(len(masters), np.flatnonzero(fixed_c))
    Pc = Nd.T @ P
    Pc[np.repeat(fixed_c, 3)] = 0.0
    Uc = np.zeros_like(Pc)
    Uc[free_c] = sla.solve(Kc[np.ix_(free_c, free_c)], Pc[free_c], assume_a="pos")
    kc = min(k_modes, len(free_c))
    w2, Y = sla.eigh(Kc[np.ix_(free_c, free_c)], Mc[np.ix_(free_c, free_c)], subset_by_index=[0, kc - 1])
    modes_c = np.zeros((len(Kc), kc))
    modes_c[free_c] = Y
    N = sp.csr_matrix(Nd)
    Kc_s, Mc_s = sp.csr_matrix(Kc), sp.csr_matrix(Mc)
    return CoarsePhysics(
        K=Kc_s, M=Mc_s, D=(alpha * Mc_s + beta * Kc_s).tocsr(), free=free_c, P=Pc, U=Uc,
        modes=modes_c, omega2=w2, modal_damping=alpha + beta * w2, interpolation=N,
        nodes=np.asarray(model.vertices, dtype=np.float64)[masters],
        triangles=np.asarray(model.coarse_triangles, dtype=np.int64), fixed=fixed_c, masters=masters)


def coarse_shell(model, material: SkinMaterial = DEFAULT_SKIN, *, cut_mouth: bool = True,
                 extrapolate: float = 0.0):
    """The literal alternative: a shell FEM on the coarse centroid triangles (fixed: the model's
    ``coarse_fixed``) and barycentric (x, y) interpolation coarse→fine.  Returns
    (K_c, M_c, free_c, N) — used by the benchmark to compare with :func:`build_coarse`."""
    V = np.asarray(model.vertices, dtype=np.float64)
    cn = np.asarray(model.coarse_nodes, dtype=np.float64)
    ct = np.asarray(model.coarse_triangles, dtype=np.int64)
    ct = ct[_valid_triangles(cn, ct)]
    seam_xy = V[np.asarray(model.upper_lip_seam)][:, :2]
    if cut_mouth:
        ct = muscles.cut_coarse_triangles(cn, ct, seam_xy)
    node_t = material.node_thickness(np.arange(len(cn)))
    Kc, Mc, _ = _shell(cn, ct, node_t[ct].mean(axis=1), material, foundation_t=node_t)
    free_c = fem.free_dofs(len(cn), np.flatnonzero(model.coarse_fixed))
    N = muscles.interpolation_matrix(V, cn, ct, seam_xy if cut_mouth else None, fixed=model.fixed,
                                     extrapolate=extrapolate)
    return Kc, Mc, free_c, N


def _build(model, material: SkinMaterial, k_modes: int) -> dict:
    t0 = time.perf_counter()
    V = np.asarray(model.vertices, dtype=np.float64)
    T_all = np.asarray(model.triangles, dtype=np.int64)
    n = len(V)
    ok = _valid_triangles(V, T_all)
    T = T_all[ok]
    thickness = material.triangle_thickness(T, np.asarray(model.triangle_region)[ok], n)
    K, M, Kf = _shell(V, T, thickness, material)
    free = fem.free_dofs(n, np.flatnonzero(model.fixed))

    omega2, modes = modal_analysis(K, M, free, k_modes)     # first: it rejects a singular K
    resp = muscles.muscle_responses(model, K, free, foundation=Kf)
    omega = np.sqrt(omega2)
    alpha, beta = material.rayleigh(omega[0], omega[-1])
    D = fem.rayleigh_damping(M, K, alpha, beta)

    # coarse level (§4.3): 80 nodes at the region centroids, reduced from the fine FEM
    coarse = build_coarse(model, K, M, free, resp.P, alpha, beta, k_modes)

    out = {
        "P": resp.P, "U": resp.U, "free": free, "modes": modes, "omega2": omega2,
        "modal_damping": alpha + beta * omega2, "alpha": np.float64(alpha), "beta": np.float64(beta),
        "thickness": thickness, "force_scale": resp.force_scale, "contact_pairs": resp.contact_pairs_active,
        "dropped_triangles": np.int64((~ok).sum()),
        "c_free": coarse.free, "c_P": coarse.P, "c_U": coarse.U, "c_modes": coarse.modes,
        "c_omega2": coarse.omega2, "c_modal_damping": coarse.modal_damping, "c_nodes": coarse.nodes,
        "c_triangles": coarse.triangles, "c_fixed": coarse.fixed, "c_masters": coarse.masters,
    }
    for name, A in (("K", K), ("M", M), ("D", D), ("c_K", coarse.K), ("c_M", coarse.M), ("c_D", coarse.D),
                    ("c_N", coarse.interpolation)):
        out.update(_csr_pack(name, A))
    out["build_seconds"] = np.float64(time.perf_counter() - t0)
    return out


def _assemble(d: dict, model_hash: str, key: str, from_cache: bool) -> FacePhysics:
    coarse = CoarsePhysics(
        K=_csr_unpack(d, "c_K"), M=_csr_unpack(d, "c_M"), D=_csr_unpack(d, "c_D"), free=d["c_free"],
        P=d["c_P"], U=d["c_U"], modes=d["c_modes"], omega2=d["c_omega2"],
        modal_damping=d["c_modal_damping"], interpolation=_csr_unpack(d, "c_N"), nodes=d["c_nodes"],
        triangles=d["c_triangles"], fixed=d["c_fixed"], masters=d["c_masters"])
    return FacePhysics(
        model_hash=model_hash, K=_csr_unpack(d, "K"), M=_csr_unpack(d, "M"), D=_csr_unpack(d, "D"),
        free=d["free"], P=d["P"], U=d["U"], modes=d["modes"], omega2=d["omega2"],
        modal_damping=d["modal_damping"], coarse=coarse, alpha=float(d["alpha"]), beta=float(d["beta"]),
        thickness=d["thickness"], force_scale=d["force_scale"], contact_pairs=d["contact_pairs"],
        dropped_triangles=int(d["dropped_triangles"]), build_seconds=float(d["build_seconds"]),
        from_cache=from_cache, cache_key=key)


_MEMO: dict[str, FacePhysics] = {}


def physics_key(model, *, k_modes: int = 80, material: SkinMaterial = DEFAULT_SKIN) -> str:
    muscle_table = [list(ACTUATOR_IDS), ACTUATION_UNIT_MM, JAW_UNIT_DEG, muscles.JAW_SPRING_FACTOR]
    return content_hash("face_physics", CODE_VERSION, model.hash(), material.as_dict(), muscle_table,
                        int(k_modes))


def face_physics(model, *, k_modes: int = 80, material: SkinMaterial = DEFAULT_SKIN,
                 use_memory: bool = True) -> FacePhysics:
    """Build (or load from the disk cache) the physics of ``model``; see the module docstring."""
    if not isinstance(k_modes, (int, np.integer)) or k_modes < 1:
        raise ValueError(f"k_modes must be a positive integer, got {k_modes!r}")
    if len(model.muscles) != N_ACTUATORS:
        raise ValueError(f"model has {len(model.muscles)} muscles, expected {N_ACTUATORS}")
    key = physics_key(model, k_modes=k_modes, material=material)
    if use_memory and key in _MEMO:
        return _MEMO[key]
    path = cache_dir() / f"{CACHE_KIND}-{key[:32]}.npz"
    existed = path.exists()
    built: list[bool] = []

    def build():
        built.append(True)
        return _build(model, material, int(k_modes))

    d = cached(CACHE_KIND, key, build)
    phys = _assemble(d, model.hash(), key, from_cache=existed and not built)
    _MEMO[key] = phys
    return phys


#: Bump when :func:`solver.muscles.insertion_derivatives` changes its numbers.
INSERTION_CODE_VERSION = "insertion-1"
_INSERTION_MEMO: dict[str, np.ndarray] = {}


def insertion_derivatives(model, physics: FacePhysics, *, step: float = muscles.INSERTION_STEP) -> np.ndarray:
    """(3n, 36, 2) ∂U/∂s of ``model``'s linear muscles (:func:`solver.muscles.insertion_derivatives`),
    disk-cached under the physics' key: four more sets of static solves on the same stiffness."""
    key = content_hash("insertion_derivatives", INSERTION_CODE_VERSION,
                       physics.cache_key or physics_key(model), float(step))
    if key not in _INSERTION_MEMO:
        d = cached("insertion", key, lambda: {"dU": muscles.insertion_derivatives(
            model, physics.K, physics.free, step=step)})
        _INSERTION_MEMO[key] = d["dU"]
    return _INSERTION_MEMO[key]


def calibrated_responses(model, physics: FacePhysics, shift) -> np.ndarray:
    """(3n, 36) mm per unit actuation: ``U + ∂U/∂s · s``, the static responses with each linear
    muscle's insertion shifted by ``shift`` (36, 2; fractions of its length in x, y) to first order
    (``TrackerOptions.calibrate_insertions``)."""
    dU = insertion_derivatives(model, physics)                      # (3n, 36, 2)
    return np.asarray(physics.U) + np.einsum("nmk,mk->nm", dU, np.asarray(shift, dtype=np.float64))


def clear_memory_cache() -> None:
    """Forget in-process results (the disk cache stays)."""
    _INSERTION_MEMO.clear()
    _MEMO.clear()


# --- dynamics ------------------------------------------------------------------------------------
def modal_zoh(omega2: np.ndarray, modal_damping: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of q̈ + c q̇ + ω² q = f per mode.

    Returns (Ad (k,2,2), Bd (k,2)): [q, q̇]_{t+dt} = Ad [q, q̇]_t + Bd f, f held over the step.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive time step in seconds, got {dt!r}")
    k = len(omega2)
    Ad = np.empty((k, 2, 2))
    Bd = np.empty((k, 2))
    for i in range(k):
        A = np.zeros((3, 3))
        A[0, 1] = 1.0
        A[1, 0] = -omega2[i]
        A[1, 1] = -modal_damping[i]
        A[1, 2] = 1.0
        E = sla.expm(A * dt)
        Ad[i], Bd[i] = E[:2, :2], E[:2, 2]
    return Ad, Bd


def _check_actuations(physics, actuations) -> np.ndarray:
    a = np.asarray(actuations, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != physics.P.shape[1]:
        raise ValueError(f"actuations must be (T, {physics.P.shape[1]}), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("actuations contain non-finite values")
    return a


def simulate(physics: FacePhysics, actuations_over_time, dt: float, *, method: str = "modal",
             k: int | None = None, return_modal: bool = False):
    """Integrate Eq. 4.1 from rest for actuations held over each frame (zero-order hold).

    ``actuations_over_time`` (T,36): row i acts on [i·dt, (i+1)·dt).  Returns (T, 3n) displacements
    in mm at the end of each interval (time (i+1)·dt) — or, with ``return_modal`` (modal method
    only), a tuple (q (T,k), displacements (T,3n)).  ``k`` limits the modes used (default all).
    ``method``: "modal" (exact per mode + quasi-static correction for the truncated modes) or
    "newmark" (average acceleration on the full free-DOF system).
    """
    a = _check_actuations(physics, actuations_over_time)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive time step in seconds, got {dt!r}")
    if method == "modal":
        Phi = physics.modes[:, :k]
        w2, c = physics.omega2[:k], physics.modal_damping[:k]
        Ad, Bd = modal_zoh(w2, c, dt)
        F = a @ (Phi.T @ physics.P).T                    # (T,k) generalised loads
        # quasi-static share of the truncated modes: U - Φ Φᵀ M U (exact at rest)
        R = physics.U - Phi @ (Phi.T @ np.asarray(physics.M @ physics.U))
        x = np.zeros((Phi.shape[1], 2))
        q = np.empty((len(a), Phi.shape[1]))
        for i in range(len(a)):
            x = np.einsum("kij,kj->ki", Ad, x) + Bd * F[i][:, None]
            q[i] = x[:, 0]
        u = q @ Phi.T + a @ R.T
        return (q, u) if return_modal else u
    if method == "newmark":
        if return_modal:
            raise ValueError("return_modal needs method='modal'")
        return _newmark(physics, a, dt)
    raise ValueError(f"unknown method {method!r}; expected 'modal' or 'newmark'")


def _newmark(physics: FacePhysics, a: np.ndarray, dt: float) -> np.ndarray:
    """Newmark average acceleration (γ = 1/2, β = 1/4) on the free DOFs, one LU for all steps."""
    f = physics.free
    K = physics.K[f][:, f].tocsc()
    M = physics.M[f][:, f].tocsc()
    D = physics.D[f][:, f].tocsc()
    lu = spla.splu((K + (2.0 / dt) * D + (4.0 / dt**2) * M).tocsc())
    Pf = physics.P[f]
    u = np.zeros(len(f))
    v = np.zeros(len(f))
    acc = np.zeros(len(f))          # at rest with no load
    out = np.zeros((len(a), physics.K.shape[0]))
    for i in range(len(a)):
        r = Pf @ a[i] + M @ ((4.0 / dt**2) * u + (4.0 / dt) * v + acc) + D @ ((2.0 / dt) * u + v)
        un = lu.solve(r)
        vn = (2.0 / dt) * (un - u) - v
        acc = (4.0 / dt**2) * (un - u) - (4.0 / dt) * v - acc
        u, v = un, vn
        out[i, f] = u
    return out


def phase_profile(n_frames: int, dt: float, peak: np.ndarray, *, t_apply: float = 0.3,
                  t_hold: float = 0.6, t_release: float = 0.3, t_start: float = 0.1) -> np.ndarray:
    """(T,36) actuations with the thesis's phases (§6.2, Fig. 6-8): rest, application (smooth rise
    to ``peak``), hold, release (smooth fall) and relaxation (zero)."""
    t = np.arange(n_frames) * dt
    s = np.clip((t - t_start) / t_apply, 0, 1)
    r = np.clip((t - t_start - t_apply - t_hold) / t_release, 0, 1)
    smooth = lambda x: x * x * (3 - 2 * x)  # noqa: E731
    env = smooth(s) * (1 - smooth(r))
    return env[:, None] * np.asarray(peak, dtype=np.float64)[None, :]
