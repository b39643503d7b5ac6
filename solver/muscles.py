"""Muscle actuators on the skin FEM: force pattern P (3n × 36) and static responses U = K⁻¹P.

Thesis §4.2 "Models for muscle" and §4.3: the 36 muscles attach to the fine mesh; their forces are
the load R = P a of Eq. 4.1 (a: the 36 actuations).  Three kinds (``facemodel.Muscle.kind``):

* **linear** (Waters 1987): every zone vertex is pulled straight toward the bony origin with the
  face model's smooth zone weight, ``f_v = w_v (o - x_v)/|o - x_v|``.
* **sphincter** parts (orbicularis oris upper/lower halves, orbicularis oculi orbital/palpebral
  rings), modelled as a chain of linear elements: the tension T of a curved chain presses each of its
  points toward the centre of curvature with T/R (Laplace); for the rings of these muscles that is
  the ring centre (``Muscle.origin``), so each zone vertex is pulled toward the ring centre
  ("purse string").  The pull is taken in 3-D: the centre lies under the skin, so the lips are also
  pressed back against the teeth.
* **jaw** (``jaw_drop``): not a skin muscle but the rotation of the mandible about the x axis through
  ``jaw_pivot``.  The skin is tied to the rotating bone by springs whose stiffness is proportional
  to ``jaw_weights`` (chin 1: follows rigidly; cheeks/lips blend), the rest of the skin responds
  elastically: ``(K + S) u = S d_rigid``.  Its column of U is that response for 15° and its column
  of P is the equivalent nodal load ``K U`` on the free DOFs, so ``U = K⁻¹P`` holds for all 36.

**Unit** (DESIGN.md): each force column is scaled so the static travel of the muscle's
``insertion_vertex`` is 10 mm (jaw: 15° of rotation).

**Lip contact**: the mouth seam has separate upper/lower vertices.  A muscle that pushes the lower
lip up (mentalis, orbicularis oris) would, in a linear model, let the lower seam pass through the
upper one.  Each response is therefore solved with unilateral contact between the seam pairs (active
set on the small Schur complement, exact Lagrange multipliers); the contact forces (equal and
opposite pairs) are part of that muscle's P, so again U = K⁻¹P.

**Multi-grid** (§4.3): the coarse mesh's loads are the fine loads restricted by the transpose of the
coarse→fine interpolation (virtual work), ``P_c = Nᵀ P``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .actuators import ACTUATION_UNIT_MM, ACTUATOR_IDS, JAW_UNIT_DEG, N_ACTUATORS

#: Spring stiffness tying jaw-following skin to the mandible, as a multiple of the median
#: translational stiffness of the skin nodes (w = 1 vertices follow the bone to within a few %).
JAW_SPRING_FACTOR = 50.0


class MuscleError(ValueError):
    """A muscle cannot act on the mesh (empty zone, insertion not moved, ...)."""


# --- force patterns ------------------------------------------------------------------------------
def muscle_force(vertices: np.ndarray, muscle) -> np.ndarray:
    """(3n,) unscaled nodal force of one linear or sphincter muscle (see the module docstring)."""
    V = np.asarray(vertices, dtype=np.float64)
    zv = np.asarray(muscle.zone_vertices, dtype=np.int64)
    zw = np.asarray(muscle.zone_weights, dtype=np.float64)
    if len(zv) == 0 or not np.any(zw > 0):
        raise MuscleError(f"muscle {muscle.id} has an empty zone")
    if muscle.kind not in ("linear", "sphincter"):
        raise MuscleError(f"muscle {muscle.id} of kind {muscle.kind!r} is not a force actuator")
    d = np.asarray(muscle.origin, dtype=np.float64)[None, :] - V[zv]
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(dist < 1e-9):
        raise MuscleError(f"muscle {muscle.id}: a zone vertex coincides with the origin")
    F = np.zeros((len(V), 3))
    np.add.at(F, zv, zw[:, None] * d / dist)
    return F.ravel()


def jaw_rigid_displacement(vertices: np.ndarray, pivot: np.ndarray,
                           degrees: float = JAW_UNIT_DEG) -> np.ndarray:
    """(n,3) rigid rotation of every vertex by ``degrees`` about +x through ``pivot`` (jaw opens:
    chin down and back for positive angles, with +z toward the camera)."""
    V = np.asarray(vertices, dtype=np.float64)
    r = V - np.asarray(pivot, dtype=np.float64)
    th = np.radians(degrees)
    c, s = np.cos(th), np.sin(th)
    rot = np.c_[r[:, 0], c * r[:, 1] - s * r[:, 2], s * r[:, 1] + c * r[:, 2]]
    return rot - r


def move_insertion(model, muscle, offset):
    """``muscle`` (linear) with its insertion moved on the skin by the in-plane ``offset`` (2,) mm:
    the zone of influence moves with it (its weights re-sampled at ``x − offset``), the insertion
    vertex becomes the zone vertex nearest the moved point, fixed nodes stay out of the zone.
    ``None`` when the moved zone holds fewer than 3 vertices (moved off the skin)."""
    import dataclasses
    from scipy.interpolate import LinearNDInterpolator
    V = np.asarray(model.vertices, dtype=np.float64)
    d = np.asarray(offset, dtype=np.float64)
    w = np.zeros(len(V))
    w[np.asarray(muscle.zone_vertices)] = np.asarray(muscle.zone_weights)
    moved = LinearNDInterpolator(V[:, :2], w, fill_value=0.0)(V[:, :2] - d)
    moved[np.asarray(model.fixed, bool)] = 0.0
    zone = np.flatnonzero(moved > 1e-3)
    if len(zone) < 3:
        return None
    target = np.asarray(muscle.insertion, dtype=np.float64) + np.array([d[0], d[1], 0.0])
    cand = zone[np.argsort(np.linalg.norm(V[zone, :2] - target[:2], axis=1))]
    iv = int(cand[0])
    path = np.asarray(muscle.path, dtype=np.float64).copy()
    path[-1] = V[iv]
    return dataclasses.replace(muscle, insertion=V[iv].copy(), path=path, zone_vertices=zone,
                               zone_weights=np.clip(moved[zone], 1e-3, 1.0), insertion_vertex=iv)


def muscle_length(muscle) -> float:
    """Origin-to-insertion distance (mm)."""
    return float(np.linalg.norm(np.asarray(muscle.insertion) - np.asarray(muscle.origin)))


#: Central-difference step of :func:`insertion_derivatives`, as a fraction of each muscle's length.
INSERTION_STEP = 0.05


def insertion_derivatives(model, K: sp.spmatrix, free: np.ndarray, *, step: float = INSERTION_STEP,
                          foundation: sp.spmatrix | None = None) -> np.ndarray:
    """(3n, 36, 2) ∂U/∂s: how each linear muscle's static response (unit actuation, as
    :func:`muscle_responses`) changes when its insertion moves by ``s`` times the muscle's length
    along x / y on the skin.  Central differences at ±``step``; zero for the sphincters and the jaw
    (their geometry is the rings' and the mandible's).  K is unchanged by a moved insertion, so
    all four shifted sets share one factorisation.
    """
    import dataclasses
    solver = StaticSolver(K, free, seam_pairs(model))
    n3 = K.shape[0]
    out = np.zeros((n3, N_ACTUATORS, 2))
    linear = [j for j, m in enumerate(model.muscles) if m.kind == "linear"]
    for c in range(2):
        shifted = []
        for sign in (1.0, -1.0):
            muscles = list(model.muscles)
            for j in linear:
                e = np.zeros(2)
                e[c] = sign * step * muscle_length(model.muscles[j])
                muscles[j] = move_insertion(model, model.muscles[j], e) or model.muscles[j]
            shifted.append(muscle_responses(dataclasses.replace(model, muscles=tuple(muscles)), K, free,
                                            foundation=foundation, solver=solver).U)
        out[:, linear, c] = (shifted[0][:, linear] - shifted[1][:, linear]) / (2.0 * step)
    return out


# --- the static solver with lip contact ----------------------------------------------------------
class StaticSolver:
    """K u = F on the free DOFs (one sparse LU), optionally with unilateral seam contact."""

    def __init__(self, K: sp.spmatrix, free: np.ndarray, contact_pairs: np.ndarray | None = None):
        self.n = K.shape[0]
        self.free = np.asarray(free, dtype=np.int64)
        self.K = sp.csr_matrix(K)
        self.Kff = self.K[self.free][:, self.free].tocsc()
        self.lu = spla.splu(self.Kff)
        self.pos = np.full(self.n, -1, dtype=np.int64)
        self.pos[self.free] = np.arange(len(self.free))
        pairs = np.zeros((0, 2), np.int64) if contact_pairs is None else np.asarray(contact_pairs, np.int64)
        # only pairs of distinct, free vertices can separate
        keep = (pairs[:, 0] != pairs[:, 1]) if len(pairs) else np.zeros(0, bool)
        pairs = pairs[keep]
        ok = (self.pos[3 * pairs[:, 0] + 1] >= 0) & (self.pos[3 * pairs[:, 1] + 1] >= 0) if len(pairs) else keep
        self.pairs = pairs[ok]                            # (p,2): (upper vertex, lower vertex)
        p = len(self.pairs)
        if p:
            # gap opening g = Δy_up - Δy_lo >= 0;  C u = Δy_lo - Δy_up <= 0
            rows = np.repeat(np.arange(p), 2)
            cols = np.c_[self.pos[3 * self.pairs[:, 1] + 1], self.pos[3 * self.pairs[:, 0] + 1]].ravel()
            vals = np.tile([1.0, -1.0], p)
            self.C = sp.csr_matrix((vals, (rows, cols)), shape=(p, len(self.free)))
            self.Z = self.lu.solve(self.C.T.toarray())   # K⁻¹ Cᵀ (f × p)
            self.S = self.C @ self.Z                      # Schur complement (p × p)

    def solve(self, F: np.ndarray) -> np.ndarray:
        """Full-length u with zeros on the fixed DOFs (no contact)."""
        u = np.zeros(self.n)
        u[self.free] = self.lu.solve(np.asarray(F, dtype=np.float64)[self.free])
        return u

    def solve_contact(self, F: np.ndarray, max_iter: int = 50) -> tuple[np.ndarray, np.ndarray]:
        """(u, contact force) with the lower seam never above the upper one (active set, exact)."""
        uf = self.lu.solve(np.asarray(F, dtype=np.float64)[self.free])
        Fc = np.zeros(self.n)
        if not len(self.pairs):
            u = np.zeros(self.n)
            u[self.free] = uf
            return u, Fc
        g0 = self.C @ uf                                  # > 0: penetration
        scale = max(np.abs(uf).max(), 1e-300)
        active = g0 > 1e-12 * scale
        lam = np.zeros(len(self.pairs))
        for _ in range(max_iter):
            lam[:] = 0.0
            if active.any():
                A = np.flatnonzero(active)
                lam[A] = np.linalg.solve(self.S[np.ix_(A, A)], g0[A])
            g = g0 - self.S @ lam
            new = (active & (lam >= 0)) | (~active & (g > 1e-10 * scale))
            if np.array_equal(new, active):
                break
            active = new
        else:
            raise MuscleError("lip contact active set did not converge")
        uf = uf - self.Z @ lam
        u = np.zeros(self.n)
        u[self.free] = uf
        Fc[self.free] = -(self.C.T @ lam)
        return u, Fc


@dataclass
class MuscleResponses:
    P: np.ndarray           # (3n,36) force pattern (unit actuation), contact and jaw loads included
    U: np.ndarray           # (3n,36) static responses (mm per unit actuation)
    force_scale: np.ndarray  # (36,) N per unit of the raw pattern (jaw: 1)
    contact_pairs_active: np.ndarray  # (36,) number of seam pairs in contact at actuation 1


def seam_pairs(model) -> np.ndarray:
    up = np.asarray(model.upper_lip_seam, dtype=np.int64)
    lo = np.asarray(model.lower_lip_seam, dtype=np.int64)
    if len(up) != len(lo):
        raise MuscleError(f"lip seams differ in length ({len(up)} upper, {len(lo)} lower)")
    return np.c_[up, lo]


def jaw_response(model, K: sp.spmatrix, free: np.ndarray, *, foundation: sp.spmatrix | None = None,
                 vertices=None, jaw_weights=None, pivot=None) -> np.ndarray:
    """(3n,) static response to 15° of jaw rotation: skin on springs ∝ jaw weight to the bone.

    ``K`` is the full stiffness, ``foundation`` the part of it that ties the skin to bone (if any):
    under a jaw-following vertex that bone is the mandible, so the foundation pulls toward the
    blended jaw motion ``w d`` rather than toward rest: ``(K + S) u = S d + K_f (w d)``.
    """
    V = model.vertices if vertices is None else vertices
    w = np.asarray(model.jaw_weights if jaw_weights is None else jaw_weights, dtype=np.float64)
    pivot = model.jaw_pivot if pivot is None else pivot
    if not np.any(w > 0):
        raise MuscleError("jaw_drop: no vertex follows the jaw (all jaw_weights are 0)")
    K = sp.csr_matrix(K)
    free = np.asarray(free, dtype=np.int64)
    d = jaw_rigid_displacement(V, pivot).ravel()
    diag = K.diagonal()[free]
    k_s = JAW_SPRING_FACTOR * float(np.median(diag[diag > 0]))
    s = k_s * np.repeat(w, 3)[free]
    A = (K[free][:, free] + sp.diags(s)).tocsc()
    rhs = s * d[free]
    if foundation is not None:
        rhs = rhs + (sp.csr_matrix(foundation) @ (np.repeat(w, 3) * d))[free]
    u = np.zeros(K.shape[0])
    u[free] = spla.splu(A).solve(rhs)
    return u


def muscle_responses(model, K: sp.spmatrix, free: np.ndarray, *, contact: bool = True,
                     foundation: sp.spmatrix | None = None,
                     solver: StaticSolver | None = None) -> MuscleResponses:
    """Force pattern P and responses U = K⁻¹P of the 36 actuators on the fine mesh, scaled to the
    actuation unit (insertion travel 10 mm; jaw 15°), with lip-seam contact."""
    if tuple(m.id for m in model.muscles) != ACTUATOR_IDS:
        raise MuscleError("model.muscles must list the 36 actuators in ACTUATOR_IDS order")
    n3 = K.shape[0]
    if solver is None:
        solver = StaticSolver(K, free, seam_pairs(model) if contact else None)
    P = np.zeros((n3, N_ACTUATORS))
    U = np.zeros((n3, N_ACTUATORS))
    scale = np.ones(N_ACTUATORS)
    active = np.zeros(N_ACTUATORS, dtype=np.int64)
    Kc = sp.csr_matrix(K)
    for j, m in enumerate(model.muscles):
        if m.kind == "jaw":
            u = jaw_response(model, K, free, foundation=foundation)
            f = np.zeros(n3)
            f[solver.free] = (Kc @ u)[solver.free]
            P[:, j], U[:, j] = f, u
            continue
        F = muscle_force(model.vertices, m)
        u, Fc = solver.solve_contact(F) if contact else (solver.solve(F), np.zeros(n3))
        travel = np.linalg.norm(u[3 * m.insertion_vertex: 3 * m.insertion_vertex + 3])
        if not travel > 1e-12:
            raise MuscleError(f"muscle {m.id}: its insertion vertex {m.insertion_vertex} does not move "
                              "(fixed node or zone far from it)")
        s = ACTUATION_UNIT_MM / travel
        scale[j] = s
        active[j] = int(np.count_nonzero(Fc)) // 2
        P[:, j] = s * (F + Fc)
        U[:, j] = s * u
    # loads on fixed DOFs go straight into the supports: keep P on the free DOFs only
    fixed = np.ones(n3, dtype=bool)
    fixed[solver.free] = False
    P[fixed] = 0.0
    return MuscleResponses(P, U, scale, active)


# --- multi-grid: coarse mesh and interpolation ---------------------------------------------------
def _segments_cross(p1, p2, q1, q2) -> np.ndarray:
    """Proper intersection of segments p1p2 and q1q2 (broadcast over leading axes, 2-D points)."""
    def orient(a, b, c):
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def _crosses_polyline(a: np.ndarray, b: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Whether each segment a→b (..., 2) crosses the polyline (s, 2)."""
    hit = np.zeros(np.broadcast_shapes(a.shape, b.shape)[:-1], dtype=bool)
    for q1, q2 in zip(line[:-1], line[1:]):
        hit |= _segments_cross(a, b, q1, q2)
    return hit


def cut_coarse_triangles(coarse_nodes: np.ndarray, coarse_triangles: np.ndarray,
                         seam_xy: np.ndarray) -> np.ndarray:
    """The coarse triangles whose edges do not cross the mouth seam (frontal plane).

    The fine mesh is open along the mouth (separate upper/lower lip vertices, thesis's lips can part);
    a coarse triangle bridging the seam would glue the lips together and make the coarse model's
    lowest modes (the lips) unlike the fine one's, so the coarse mesh gets the same opening.
    """
    C = np.asarray(coarse_nodes, dtype=np.float64)[:, :2]
    T = np.asarray(coarse_triangles, dtype=np.int64)
    line = np.asarray(seam_xy, dtype=np.float64)[:, :2]
    a, b = C[T], C[T[:, [1, 2, 0]]]
    return T[~_crosses_polyline(a, b, line).any(axis=1)]


def interpolation_matrix(fine_xy: np.ndarray, coarse_nodes: np.ndarray,
                         coarse_triangles: np.ndarray, seam_xy: np.ndarray | None = None,
                         fixed: np.ndarray | None = None, extrapolate: float = 0.0) -> sp.csr_matrix:
    """(3n × 3n_c) coarse→fine interpolation: barycentric coordinates in the (x, y) plane of the
    coarse triangle containing each fine vertex (outside the coarse mesh: the triangle it is
    closest to in barycentric terms, its coordinates clamped below at ``-extrapolate`` and
    renormalised: 0 holds the coarse boundary value, 1 extrapolates linearly up to one triangle out).

    With ``seam_xy`` a fine vertex only uses coarse triangles on its own side of the mouth seam
    (the segment from the vertex to the triangle's centroid must not cross it).  Rows of fine
    ``fixed`` vertices are zero (they never move).
    """
    p = np.asarray(fine_xy, dtype=np.float64)[:, :2]
    C = np.asarray(coarse_nodes, dtype=np.float64)[:, :2]
    T = np.asarray(coarse_triangles, dtype=np.int64)
    a, b, c = C[T[:, 0]], C[T[:, 1]], C[T[:, 2]]
    v0, v1 = b - a, c - a
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]                        # (m_c,)
    d = p[:, None, :] - a[None, :, :]                                      # (n, m_c, 2)
    l1 = (d[..., 0] * v1[None, :, 1] - d[..., 1] * v1[None, :, 0]) / det
    l2 = (v0[None, :, 0] * d[..., 1] - v0[None, :, 1] * d[..., 0]) / det
    lam = np.stack([1.0 - l1 - l2, l1, l2], axis=-1)                       # (n, m_c, 3)
    score = lam.min(axis=-1)
    if seam_xy is not None:
        centroid = (a + b + c) / 3.0
        wrong_side = _crosses_polyline(p[:, None, :], centroid[None, :, :], np.asarray(seam_xy)[:, :2])
        score = np.where(wrong_side, score - 1e6, score)
    best = np.argmax(score, axis=1)
    L = np.clip(lam[np.arange(len(p)), best], -float(extrapolate), None)
    L /= L.sum(axis=1, keepdims=True)
    if fixed is not None:
        L[np.asarray(fixed, dtype=bool)] = 0.0
    nodes = T[best]                                                        # (n,3)
    rows = (3 * np.arange(len(p))[:, None, None] + np.arange(3)[None, None, :])  # (n,1,3)
    rows = np.broadcast_to(rows, (len(p), 3, 3))
    cols = 3 * nodes[:, :, None] + np.arange(3)[None, None, :]
    vals = np.broadcast_to(L[:, :, None], (len(p), 3, 3))
    N = sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * len(p), 3 * len(C)))
    N.eliminate_zeros()
    return N


def coarse_responses(P_fine: np.ndarray, N: sp.spmatrix, Kc: sp.spmatrix,
                     free_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P_c, U_c): fine loads restricted to the coarse mesh by virtual work (P_c = Nᵀ P with zero
    on the coarse fixed DOFs) and the coarse static responses U_c = K_c⁻¹ P_c."""
    Pc = np.asarray(N.T @ P_fine)
    mask = np.zeros(Kc.shape[0], bool)
    mask[free_c] = True
    Pc[~mask] = 0.0
    Uc = np.zeros_like(Pc)
    Kff = sp.csr_matrix(Kc)[free_c][:, free_c].tocsc()
    Uc[free_c] = spla.splu(Kff).solve(Pc[free_c])
    return Pc, Uc
