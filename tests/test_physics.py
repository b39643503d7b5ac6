"""FacePhysics: modal analysis (Eq. 6.4, 6.6), damping, dynamics (Eq. 4.1) and the disk cache."""
from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.sparse as sp

from solver import physics
from solver.actuators import ACTUATOR_INDEX, N_ACTUATORS, expression_actuations
from solver.facemodel import FaceShape, generic_face
from solver.physics import face_physics, simulate


@pytest.fixture(scope="module")
def face():
    return generic_face()


@pytest.fixture(scope="module")
def phys(face):
    return face_physics(face)


def test_contract_shapes(phys, face):
    n3 = 3 * len(face.vertices)
    for A in (phys.K, phys.M, phys.D):
        assert sp.isspmatrix_csr(A) and A.shape == (n3, n3)
    assert phys.P.shape == phys.U.shape == (n3, N_ACTUATORS)
    assert phys.modes.shape[0] == n3 and phys.modes.shape[1] >= 80
    assert phys.omega2.shape == phys.modal_damping.shape == (phys.modes.shape[1],)
    assert phys.model_hash == face.hash()
    fixed_dofs = np.flatnonzero(np.repeat(face.fixed, 3))
    assert np.array_equal(np.sort(np.r_[phys.free, fixed_dofs]), np.arange(n3))
    assert phys.coarse.interpolation.shape == (n3, 240)


def test_modes_solve_the_generalised_eigenproblem(phys):
    Phi, w2, f = phys.modes, phys.omega2, phys.free
    assert np.all(np.diff(w2) >= 0) and w2[0] > 0
    R = np.asarray(phys.K @ Phi)[f] - np.asarray(phys.M @ Phi)[f] * w2
    assert np.abs(R).max() <= 1e-8 * np.abs(np.asarray(phys.K @ Phi)[f]).max()
    fixed = np.setdiff1d(np.arange(Phi.shape[0]), f)
    assert np.all(Phi[fixed] == 0)


def test_modes_are_M_orthonormal_and_K_orthogonal(phys):
    Phi = phys.modes
    G = Phi.T @ np.asarray(phys.M @ Phi)
    assert np.abs(G - np.eye(len(G))).max() < 1e-10
    H = Phi.T @ np.asarray(phys.K @ Phi)
    assert np.abs(H - np.diag(phys.omega2)).max() < 1e-9 * phys.omega2.max()


def test_load_basis_equals_M_Phi(phys):
    """Eq. 6.6: Φp = K Φ Ω⁻² equals M Φ (on the free DOFs) to 1e-8."""
    Pp = phys.load_basis()
    MP = np.asarray(phys.M @ phys.modes)
    f = phys.free
    assert np.abs(Pp[f] - MP[f]).max() <= 1e-8 * np.abs(MP[f]).max()
    fixed = np.setdiff1d(np.arange(len(Pp)), f)
    assert np.all(Pp[fixed] == 0)


def test_energy_fractions_grow_with_k(phys):
    e20, e40, e80 = (phys.energy_fractions(k) for k in (20, 40, 80))
    for e in (e20, e40, e80):
        assert e.shape == (N_ACTUATORS,) and np.all(e >= 0) and np.all(e <= 1 + 1e-9)
    assert np.all(e40 >= e20 - 1e-12) and np.all(e80 >= e40 - 1e-12)
    assert np.median(e80) > 0.7
    # all modes of the free DOFs would capture everything: the fraction is a true share
    assert e80.max() < 1.0


def test_ritz_basis_keeps_the_muscle_shapes_exact(phys):
    Psi, w2, c = phys.ritz_basis()
    assert Psi.shape[1] == phys.modes.shape[1] + 36
    assert np.abs(Psi.T @ np.asarray(phys.M @ Psi) - np.eye(Psi.shape[1])).max() < 1e-9
    assert np.abs(Psi.T @ np.asarray(phys.K @ Psi) - np.diag(w2)).max() < 1e-8 * w2.max()
    U = Psi @ ((Psi.T @ phys.P) / w2[:, None])
    assert np.abs(U - phys.U).max() < 1e-6 * np.abs(phys.U).max()
    assert np.allclose(w2[:10], phys.omega2[:10], rtol=1e-8)          # low pairs are the true modes
    assert np.allclose(c, phys.alpha + phys.beta * w2)


def test_damping_is_rayleigh_and_critical_at_both_ends(phys):
    assert sp.linalg.norm(phys.D - (phys.alpha * phys.M + phys.beta * phys.K)) <= 1e-9 * sp.linalg.norm(phys.D)
    w = np.sqrt(phys.omega2)
    zeta = phys.modal_damping / (2 * w)
    assert np.allclose(phys.modal_damping, phys.alpha + phys.beta * phys.omega2)
    assert zeta[0] == pytest.approx(1.0) and zeta[-1] == pytest.approx(1.0)
    assert np.all(zeta >= 2 * np.sqrt(w[0] * w[-1]) / (w[0] + w[-1]) - 1e-12)
    # modal damping is the projection of D (Rayleigh damping is diagonal in the modes)
    C = phys.modes.T @ np.asarray(phys.D @ phys.modes)
    assert np.abs(C - np.diag(phys.modal_damping)).max() < 1e-8 * phys.modal_damping.max()


@pytest.mark.parametrize("dt", [1 / 30, 1 / 25])
@pytest.mark.parametrize("method", ["modal", "newmark"])
def test_step_response_reaches_static_within_one_percent_after_two_seconds(phys, dt, method):
    T = int(round(2.0 / dt))
    a = np.zeros((T, N_ACTUATORS))
    a[:, ACTUATOR_INDEX["zygomatic_major_l"]] = 1.0
    a[:, ACTUATOR_INDEX["jaw_drop"]] = 0.5
    u = simulate(phys, a, dt, method=method)
    static = phys.U @ a[-1]
    assert u.shape == (T, phys.K.shape[0])
    assert np.linalg.norm(u[-1] - static) <= 0.01 * np.linalg.norm(static)


def test_phases_application_release_relaxation_and_stability(phys):
    dt = 1 / 30
    peak = expression_actuations("smile")
    a = physics.phase_profile(120, dt, peak, t_apply=0.4, t_hold=1.0, t_release=0.4)
    assert a[0].max() == 0 and np.allclose(a.max(axis=0), peak) and a[-1].max() == 0
    q, u = simulate(phys, a, dt, return_modal=True)
    assert q.shape == (120, phys.modes.shape[1])
    peak_u = np.abs(phys.U @ peak).max()
    assert np.abs(u).max() <= 1.05 * peak_u                    # no overshoot beyond the static pose
    assert np.abs(u[-1]).max() < 1e-6 * peak_u                 # relaxed back to rest
    held = np.argmax(a[:, ACTUATOR_INDEX["zygomatic_major_l"]])
    assert np.abs(u[held + 15] - phys.U @ a[held + 15]).max() < 0.01 * peak_u
    # modal (exact per mode + static correction) and Newmark on the full system agree
    un = simulate(phys, a, dt, method="newmark")
    assert np.abs(un - u).max() < 0.05 * peak_u
    # long random actuation: bounded, no blow-up at video rate
    rng = np.random.default_rng(0)
    r = rng.uniform(-0.5, 1.5, (300, N_ACTUATORS))
    ur = simulate(phys, r, dt)
    assert np.all(np.isfinite(ur)) and np.abs(ur).max() < 5 * np.abs(phys.U).sum(axis=1).max()


def test_modal_zoh_matches_the_analytic_single_mode():
    w, zeta, dt, f = 10.0, 0.3, 0.05, 2.0
    Ad, Bd = physics.modal_zoh(np.array([w**2]), np.array([2 * zeta * w]), dt)
    x = np.zeros(2)
    for _ in range(10):
        x = Ad[0] @ x + Bd[0] * f
    t = 10 * dt
    wd = w * np.sqrt(1 - zeta**2)
    q = f / w**2 * (1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta * w / wd * np.sin(wd * t)))
    assert x[0] == pytest.approx(q, rel=1e-10)
    lam = np.linalg.eigvals(Ad[0])
    assert np.all(np.abs(lam) < 1)


def test_simulate_rejects_bad_input(phys):
    with pytest.raises(ValueError, match=r"\(T, 36\)"):
        simulate(phys, np.zeros((5, 35)), 1 / 30)
    with pytest.raises(ValueError, match="positive time step"):
        simulate(phys, np.zeros((5, 36)), 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        simulate(phys, np.full((5, 36), np.nan), 1 / 30)
    with pytest.raises(ValueError, match="unknown method"):
        simulate(phys, np.zeros((5, 36)), 1 / 30, method="euler")
    with pytest.raises(ValueError, match="k_modes"):
        face_physics(generic_face(), k_modes=0)


def test_cache_second_call_loads_from_disk(tmp_path, monkeypatch):
    monkeypatch.setenv("FACSPLUS_CACHE_DIR", str(tmp_path))
    model = generic_face(FaceShape(density=0.5))           # a smaller mesh keeps this quick
    first = face_physics(model, k_modes=20, use_memory=False)
    assert not first.from_cache
    files = list(tmp_path.glob("physics-*.npz"))
    assert len(files) == 1 and files[0].stat().st_size > 0
    assert not list(tmp_path.glob("*.tmp"))                  # written atomically
    physics.clear_memory_cache()
    second = face_physics(model, k_modes=20)
    assert second.from_cache
    for name in ("P", "U", "modes", "omega2", "modal_damping", "free"):
        assert np.array_equal(getattr(first, name), getattr(second, name)), name
    for name in ("K", "M", "D"):
        assert (getattr(first, name) != getattr(second, name)).nnz == 0
    assert (first.coarse.interpolation != second.coarse.interpolation).nnz == 0
    assert face_physics(model, k_modes=20) is second          # in-process memo
    # a different key (k_modes) is a different entry
    other = face_physics(model, k_modes=24, use_memory=False)
    assert other.modes.shape[1] == 24 and len(list(tmp_path.glob("physics-*.npz"))) == 2
    assert os.environ["FACSPLUS_CACHE_DIR"] == str(tmp_path)


def test_unsupported_model_is_rejected(tmp_path, monkeypatch):
    """Without fixed nodes and without the skull foundation the skin floats: a clear error."""
    import dataclasses

    from solver.materials import DEFAULT_SKIN

    monkeypatch.setenv("FACSPLUS_CACHE_DIR", str(tmp_path))
    model = generic_face(FaceShape(density=0.5))
    floating = dataclasses.replace(model, fixed=np.zeros(len(model.vertices), bool))
    with pytest.raises(physics.PhysicsError, match="rigid motions"):
        face_physics(floating, k_modes=10, material=dataclasses.replace(DEFAULT_SKIN, foundation=False),
                     use_memory=False)
    assert not list(tmp_path.glob("physics-*"))               # nothing half-written



def test_cache_rebuilds_a_truncated_entry_and_works_without_a_writable_folder(tmp_path,
                                                                              monkeypatch, caplog):
    """A partial copy of a shared cache (a zip cut short) is rebuilt, not an error on every run;
    a cache folder that cannot be written costs time, not the run (one warning)."""
    import logging

    from solver import cache

    monkeypatch.setenv("FACSPLUS_CACHE_DIR", str(tmp_path / "c"))
    calls = []

    def build():
        calls.append(1)
        return {"x": np.arange(100000.0)}

    cache.cached("probe", "k" * 32, build)
    entry = next((tmp_path / "c").glob("probe-*.npz"))
    entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
    np.testing.assert_array_equal(cache.cached("probe", "k" * 32, build)["x"], np.arange(100000.0))
    assert len(calls) == 2 and np.load(entry)["x"].size == 100000
    stale = tmp_path / "c" / ".physics-x.npz.abcd.tmp"
    stale.write_bytes(b"half")
    past = stale.stat().st_mtime - cache.STALE_TEMP_S - 1
    os.utime(stale, (past, past))
    cache.cached("probe", "j" * 32, build)
    assert not stale.exists()
    (tmp_path / "a_file").write_text("")
    monkeypatch.setenv("FACSPLUS_CACHE_DIR", str(tmp_path / "a_file" / "cache"))   # cannot exist
    with caplog.at_level(logging.WARNING, logger="facsplus"):
        for _ in range(2):
            assert cache.cached("probe", "k" * 32, build)["x"].size == 100000
    assert len(calls) == 5
    notes = [r.getMessage() for r in caplog.records if "cannot write the cache folder" in r.getMessage()]
    assert len(notes) == 1 and "FACSPLUS_CACHE_DIR" in notes[0]
