"""Muscle force patterns and static responses on the generic face (solver.muscles via FacePhysics)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from solver import muscles
from solver.actuators import ACTUATION_UNIT_MM, ACTUATOR_IDS, ACTUATOR_INDEX, ACTUATORS, mirror_actuator
from solver.facemodel import generic_face
from solver.physics import face_physics


@pytest.fixture(scope="module")
def face():
    return generic_face()


@pytest.fixture(scope="module")
def phys(face):
    return face_physics(face)


def col(phys, face, actuator_id):
    return phys.U[:, ACTUATOR_INDEX[actuator_id]].reshape(len(face.vertices), 3)


def test_every_response_is_K_inverse_P(phys):
    f = phys.free
    lu = spla.splu(phys.K[f][:, f].tocsc())
    U = np.zeros_like(phys.U)
    U[f] = lu.solve(phys.P[f])
    assert np.abs(U - phys.U).max() < 1e-6                       # mm
    assert np.all(phys.P[np.setdiff1d(np.arange(phys.K.shape[0]), f)] == 0)
    # and independently through a different sparse solver
    j = ACTUATOR_INDEX["zygomatic_major_l"]
    u = spla.spsolve(phys.K[f][:, f].tocsc(), phys.P[f, j])
    assert np.abs(u - phys.U[f, j]).max() < 1e-6


def test_actuation_unit_moves_insertion_ten_mm_and_jaw_fifteen_degrees(phys, face):
    for j, m in enumerate(face.muscles):
        u = phys.U[3 * m.insertion_vertex: 3 * m.insertion_vertex + 3, j]
        if m.kind == "jaw":
            continue
        assert np.linalg.norm(u) == pytest.approx(ACTUATION_UNIT_MM, rel=1e-9), m.id
    # jaw: the chin (weight 1) follows the 15° rigid rotation of the mandible closely
    chin = face.landmarks["chin"]
    rigid = muscles.jaw_rigid_displacement(face.vertices[[chin]], face.jaw_pivot, 15.0)[0]
    got = col(phys, face, "jaw_drop")[chin]
    assert np.linalg.norm(got - rigid) < 0.1 * np.linalg.norm(rigid)
    r = face.vertices[chin, 1:] - face.jaw_pivot[1:]          # (y, z) arm from the hinge axis
    r2 = r + got[1:]
    angle = np.degrees(np.arctan2(r[0] * r2[1] - r[1] * r2[0], r @ r2))   # about +x: opens the jaw
    assert 13.5 < angle < 15.5


def test_zygomatic_major_raises_and_draws_back_the_lip_corner(phys, face):
    for side, sx in (("l", 1.0), ("r", -1.0)):
        d = col(phys, face, f"zygomatic_major_{side}")[face.landmarks[f"mouth_corner_{side}"]]
        assert d[1] > 3.0                       # up
        assert sx * d[0] > 3.0                  # lateral (toward the subject's own side)
        assert d[2] < 0.0                       # back (away from the camera)


def test_frontalis_raises_the_brow(phys, face):
    for part, mark in (("medial", "brow_inner"), ("lateral", "brow_outer")):
        for side in "lr":
            d = col(phys, face, f"frontalis_{part}_{side}")[face.landmarks[f"{mark}_{side}"]]
            assert d[1] > 2.0, (part, side, d)


def test_corrugator_draws_the_brows_down_and_together(phys, face):
    for side, sx in (("l", 1.0), ("r", -1.0)):
        m = face.muscle(f"corrugator_supercilii_{side}")
        U = col(phys, face, m.id)
        brow = face.region_vertices(f"{'LEFT' if side == 'l' else 'RIGHT'}-BROW-MEDIAL")
        for d in (U[m.insertion_vertex], U[brow].mean(axis=0)):
            assert d[1] < -0.5                  # down
            assert sx * d[0] < -3.0             # toward the midline


def test_jaw_drop_lowers_the_chin_and_parts_the_lips(phys, face):
    U = col(phys, face, "jaw_drop")
    assert U[face.landmarks["chin"], 1] < -10.0
    opening = U[face.upper_lip_seam, 1] - U[face.lower_lip_seam, 1]
    inner = face.upper_lip_seam != face.lower_lip_seam
    assert opening[inner].min() > 0.0
    assert opening[inner].max() > 10.0
    assert U[face.landmarks["lip_lower_mid"], 1] < U[face.landmarks["lip_upper_mid"], 1] - 10.0


def test_left_right_symmetry(phys, face):
    flip = np.array([-1.0, 1.0, 1.0])
    scale = np.abs(phys.U).max()
    for a in ACTUATORS:
        other = mirror_actuator(a.id)
        Ua, Ub = col(phys, face, a.id), col(phys, face, other)
        assert np.abs(Ub - Ua[face.mirror] * flip).max() < 1e-6 * scale, (a.id, other)


def test_fixed_nodes_do_not_move(phys, face):
    U = phys.U.reshape(len(face.vertices), 3, -1)
    assert np.all(U[face.fixed] == 0.0)
    moved = np.linalg.norm(U[~face.fixed], axis=1).max(axis=1)
    assert np.mean(moved > 1e-3) > 0.9                           # the free skin does respond


def test_no_lip_self_intersection_at_full_actuation(phys, face):
    n = len(face.vertices)
    for a in (1.0, 1.5):
        for j, aid in enumerate(ACTUATOR_IDS):
            U = phys.U[:, j].reshape(n, 3) * a
            up_y = face.vertices[face.upper_lip_seam, 1] + U[face.upper_lip_seam, 1]
            lo_y = face.vertices[face.lower_lip_seam, 1] + U[face.lower_lip_seam, 1]
            assert np.all(lo_y <= up_y + 1e-9), (aid, a, (lo_y - up_y).max())


def test_contact_is_needed_and_its_forces_balance(face, phys):
    """Without contact the chin raiser pushes the lower lip through the upper one; the contact
    forces added to P are equal and opposite pairs (no net force)."""
    K, free = phys.K, phys.free
    raw = muscles.muscle_force(face.vertices, face.muscle("mentalis"))
    solver = muscles.StaticSolver(K, free, muscles.seam_pairs(face))
    u0 = solver.solve(raw)
    pen = u0.reshape(-1, 3)[face.lower_lip_seam, 1] - u0.reshape(-1, 3)[face.upper_lip_seam, 1]
    assert pen.max() > 0
    u, Fc = solver.solve_contact(raw)
    gap = u.reshape(-1, 3)[face.lower_lip_seam, 1] - u.reshape(-1, 3)[face.upper_lip_seam, 1]
    assert gap.max() < 1e-9 * np.abs(u).max()
    assert abs(Fc.sum()) < 1e-12 * np.abs(Fc).max() and np.abs(Fc).max() > 0
    assert np.all(Fc.reshape(-1, 3)[face.lower_lip_seam, 1] <= 1e-15)   # contact pushes, never pulls


def test_linear_muscle_pulls_zone_toward_origin(face):
    m = face.muscle("zygomatic_major_l")
    F = muscles.muscle_force(face.vertices, m).reshape(-1, 3)
    zone = m.zone_vertices
    to_origin = m.origin - face.vertices[zone]
    cos = np.einsum("ij,ij->i", F[zone], to_origin) / (
        np.linalg.norm(F[zone], axis=1) * np.linalg.norm(to_origin, axis=1))
    assert np.allclose(cos, 1.0)
    assert np.allclose(np.linalg.norm(F[zone], axis=1), m.zone_weights)
    outside = np.setdiff1d(np.arange(len(face.vertices)), zone)
    assert np.all(F[outside] == 0)


def test_sphincter_purses_toward_the_ring_centre(phys, face):
    U = col(phys, face, "orbicularis_oris_upper_l") + col(phys, face, "orbicularis_oris_upper_r") \
        + col(phys, face, "orbicularis_oris_lower_l") + col(phys, face, "orbicularis_oris_lower_r")
    for side, sx in (("l", 1.0), ("r", -1.0)):
        d = U[face.landmarks[f"mouth_corner_{side}"]]
        assert sx * d[0] < -3.0                 # the corners come in: the mouth narrows


def test_muscle_errors(face):
    m = face.muscle("zygomatic_major_l")
    from dataclasses import replace
    with pytest.raises(muscles.MuscleError, match="empty zone"):
        muscles.muscle_force(face.vertices, replace(m, zone_vertices=np.zeros(0, int), zone_weights=np.zeros(0)))
    with pytest.raises(muscles.MuscleError, match="not a force"):
        muscles.muscle_force(face.vertices, face.muscle("jaw_drop"))
    with pytest.raises(muscles.MuscleError, match="no vertex follows the jaw"):
        muscles.jaw_response(face, sp.identity(3 * len(face.vertices), format="csr"),
                             np.arange(3 * len(face.vertices)), jaw_weights=np.zeros(len(face.vertices)))


def test_barycentric_interpolation_reproduces_linear_fields(face):
    cn, ct = face.coarse_nodes, face.coarse_triangles
    N = muscles.interpolation_matrix(face.vertices, cn, ct)
    assert N.shape == (3 * len(face.vertices), 3 * len(cn))
    assert np.allclose(np.asarray(N.sum(axis=1)).ravel(), 1.0)          # partition of unity
    A = np.array([[0.01, -0.02, 0.0], [0.03, 0.01, 0.0], [0.0, 0.02, 0.0]])
    uc = (cn @ A.T).ravel()
    uf = (N @ uc).reshape(-1, 3)
    # inside the coarse hull (barycentric weights all positive) a linear field is exact
    exact = face.vertices @ A.T
    err = np.abs(uf - exact).max(axis=1)
    assert np.mean(err < 1e-9) > 0.5
    cut = muscles.cut_coarse_triangles(cn, ct, face.vertices[face.upper_lip_seam])
    assert 0 < len(ct) - len(cut) < 20                                   # only the mouth-bridging ones


def test_coarse_responses_match_fine_low_frequency_part(phys):
    """Multi-grid (§4.3): coarse responses, interpolated to the fine mesh, agree with the fine
    responses after projection on the first 20 fine modes (relative M-norm error <= 0.3)."""
    M, Phi = phys.M, phys.modes[:, :20]

    def proj(X):
        return Phi @ (Phi.T @ np.asarray(M @ X))

    def mnorm(X):
        return np.sqrt(np.einsum("ij,ij->j", X, np.asarray(M @ X)))

    fine = proj(phys.U)
    coarse = proj(np.asarray(phys.coarse.interpolation @ phys.coarse.U))
    err = mnorm(coarse - fine) / mnorm(fine)
    assert err.shape == (36,)
    assert np.all(err <= 0.3), dict(zip(ACTUATOR_IDS, np.round(err, 3)))


def test_coarse_level_is_consistent_with_the_fine_fem(phys, face):
    c = phys.coarse
    N = c.interpolation.toarray()
    assert N.shape == (3 * len(face.vertices), 240)
    assert np.allclose(c.K.toarray(), N.T @ (phys.K @ N), rtol=0, atol=1e-9 * np.abs(c.K).max())
    assert np.allclose(c.P, np.where(np.repeat(c.fixed, 3)[:, None], 0, N.T @ phys.P))
    md = (3 * c.masters[:, None] + np.arange(3)).ravel()
    live = ~np.repeat(c.fixed, 3)
    assert np.allclose(N[md][:, live], np.eye(240)[:, live])            # nodal interpolation
    assert np.all(N[np.repeat(face.fixed, 3)] == 0)                     # fixed fine nodes stay
    assert np.all(face.vertex_region[c.masters] == np.arange(80))      # node i is region i
    Kff = c.K.toarray()[np.ix_(c.free, c.free)]
    assert np.linalg.eigvalsh(Kff).min() > 0


def test_moved_insertion_carries_its_zone_along(face):
    mu = face.muscles[ACTUATOR_INDEX["zygomatic_major_l"]]
    offset = np.array([-3.0, 2.0])
    moved = muscles.move_insertion(face, mu, offset)
    V = face.vertices[:, :2]

    def centroid(m):
        w = np.asarray(m.zone_weights)
        return (V[np.asarray(m.zone_vertices)] * w[:, None]).sum(0) / w.sum()

    np.testing.assert_allclose(centroid(moved) - centroid(mu), offset, atol=0.6)
    assert np.linalg.norm(moved.insertion[:2] - (mu.insertion[:2] + offset)) < 2.0   # nearest vertex
    assert not np.asarray(face.fixed)[np.asarray(moved.zone_vertices)].any()
    assert muscles.move_insertion(face, mu, np.array([500.0, 0.0])) is None     # off the skin


def test_insertion_derivatives_predict_a_moved_insertions_response(face, phys):
    """∂U/∂s (central differences at ±5 % of the length) predicts more than half of what a 3 %
    move of a linear insertion along x changes in its response (median over the 27).  The mesh is
    discrete — the insertion vertex snaps to the nearest vertex, so the response is not smooth in
    s — and for the two risorius, moved along their own horizontal line, the first-order
    prediction is worse than none at this small step.  Sphincters and the jaw have none."""
    import dataclasses

    from solver.physics import insertion_derivatives
    dU = insertion_derivatives(face, phys)
    assert dU.shape == (phys.U.shape[0], len(ACTUATOR_IDS), 2)
    kinds = np.array([m.kind for m in face.muscles])
    assert np.all(dU[:, kinds != "linear"] == 0) and np.all(np.abs(dU[:, kinds == "linear"]).max(0) > 0)
    s = 0.03
    moved = [muscles.move_insertion(face, m, np.array([s * muscles.muscle_length(m), 0.0]))
             if m.kind == "linear" else m for m in face.muscles]
    U_moved = muscles.muscle_responses(dataclasses.replace(face, muscles=tuple(moved)), phys.K, phys.free).U
    lin = np.flatnonzero(kinds == "linear")
    err_plain = np.linalg.norm(U_moved[:, lin] - phys.U[:, lin], axis=0)
    err_first = np.linalg.norm(U_moved[:, lin] - phys.U[:, lin] - s * dU[:, lin, 0], axis=0)
    ratio = err_first / err_plain
    worse = {face.muscles[j].id for j in lin[ratio >= 1.0]}
    assert np.median(ratio) < 0.5 and worse <= {"risorius_l", "risorius_r"}, (np.round(ratio, 2), worse)
