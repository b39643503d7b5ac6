"""Estimation core (solver/estimation.py): ZOH dynamics, Riccati/LQR, Kalman, acceptance."""
import numpy as np
import pytest
import scipy.linalg as sla

from solver.estimation import (EstimationError, EstimatorOptions, ModalEstimator, box_least_squares, continuous_system, discretize_zoh,
                               lqr_gain, reduced_model)
from test_estimation_synth import synthetic_physics


@pytest.fixture(scope="module")
def model():
    return reduced_model(synthetic_physics(), n_modes=30)


def test_reduced_basis_holds_static_responses_exactly(model):
    ph = synthetic_physics()
    # Rayleigh–Ritz on [modes, U]: the reduced static response of any actuation is the full one.
    a = np.random.default_rng(0).uniform(-0.5, 1.5, 36)
    assert np.allclose(model.Phi @ (model.S @ a), ph.U @ a, atol=1e-9 * np.abs(ph.U).max())
    # ... and the basis stays M-orthonormal with diagonal stiffness.
    Mf = ph.M[ph.free][:, ph.free]
    Psi = model.Phi[ph.free]
    assert np.allclose(Psi.T @ (Mf @ Psi), np.eye(model.k), atol=1e-6)
    Kr = Psi.T @ (ph.K[ph.free][:, ph.free] @ Psi)
    assert np.allclose(Kr, np.diag(model.omega2), atol=1e-6 * model.omega2.max())


def test_zoh_matches_closed_form_oscillator():
    # One damped mode driven by a held force: compare with the analytic step response.
    w, z, dt, f = 2 * np.pi * 3.0, 0.1, 1 / 30, 2.0
    A = np.array([[0, 1], [-w * w, -2 * z * w]])
    B = np.array([[0], [f]])
    Ad, Bd = discretize_zoh(A, B, dt)
    assert np.allclose(Ad, sla.expm(A * dt))
    wd = w * np.sqrt(1 - z * z)
    t = dt
    step = f / w ** 2 * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z * w / wd * np.sin(wd * t)))
    assert np.isclose(Bd[0, 0], step, rtol=1e-9)
    with pytest.raises(EstimationError):
        discretize_zoh(A, B, 0.0)


def test_riccati_solution_and_cache_hit(model):
    G1, hit1 = lqr_gain(model, 1 / 25)
    G2, hit2 = lqr_gain(model, 1 / 25)
    G3, hit3 = lqr_gain(model, 1 / 24)          # the frame interval is part of the key
    assert not hit1 and hit2 and not hit3
    assert np.array_equal(G1, G2) and not np.allclose(G1, G3)
    # Closed loop Ad − Bd 𝒢 is stable (spectral radius < 1): the regulator converges.
    Ad, Bd = discretize_zoh(*continuous_system(model), 1 / 25)
    assert np.max(np.abs(np.linalg.eigvals(Ad - Bd @ G1))) < 1.0


def test_acceptance_constant_estimate_yields_known_actuations(model):
    """Issue 5 acceptance: a constant estimate equal to the static response of a* yields a* (2%)."""
    est = ModalEstimator(model, 1 / 30)
    free = ModalEstimator(model, 1 / 30, options=EstimatorOptions(feedforward_bounds=None))
    rng = np.random.default_rng(4)
    for trial, est in enumerate([est, est, free, free]):
        # Muscles pull or relax a little below tone (the default feed-forward's bounds are
        # [−0.1, 1.5]); unbounded: any sign.
        a_star = rng.uniform(-0.1, 1.2, 36) if trial < 2 else rng.uniform(-0.5, 1.2, 36)
        est.reset()
        x_hat = np.concatenate([model.S @ a_star, np.zeros(model.k)])
        for _ in range(40):                      # loop (c): the regulator drives the model
            est.a, _ = est.control(x_hat)
            est.advance_model()
        assert np.max(np.abs(est.a - a_star)) <= 0.02 * np.max(np.abs(a_star))
        # The synthesis model has reached the estimate.
        assert np.allclose(est.xm[:model.k], x_hat[:model.k], atol=0.02 * np.abs(x_hat).max())


def test_information_form_equals_textbook_kalman(model):
    est = ModalEstimator(model, 1 / 30)
    rng = np.random.default_rng(2)
    nv = 30
    k = model.k
    Cq = rng.normal(size=(2 * nv, k))
    y = rng.normal(size=2 * nv)
    L = rng.normal(size=(nv, 2, 2))
    Wm = L @ L.transpose(0, 2, 1) + 0.1 * np.eye(2)
    W = np.stack([Wm[:, 0, 0], Wm[:, 0, 1], Wm[:, 1, 1]], 1)
    est.x = rng.normal(size=2 * k) * 0.01
    P0, x0 = est.P.copy(), est.x.copy()
    est.correct(Cq, y, W)
    C = np.hstack([Cq, np.zeros((2 * nv, k))])
    R = sla.block_diag(*np.linalg.inv(Wm))
    S = C @ P0 @ C.T + R
    Kg = P0 @ C.T @ np.linalg.inv(S)
    assert np.allclose(est.x, x0 + Kg @ (y - C @ x0), atol=1e-8)
    assert np.allclose(est.P, P0 - Kg @ C @ P0, atol=1e-8 * np.abs(P0).max())


def test_tracks_a_synthetic_expression_from_noisy_displacements(model):
    ph = synthetic_physics()
    dt = 1 / 30
    est = ModalEstimator(model, dt)
    rng = np.random.default_rng(5)
    rows = np.sort(np.concatenate([np.arange(0, 3 * ph.n, 3), np.arange(1, 3 * ph.n, 3)]))
    rows = rows[~np.repeat(ph.fixed, 2)]
    Cq = model.Phi[rows]
    nv = len(rows) // 2
    a_true = np.zeros(36)
    a_true[[3, 10, 20]] = [0.8, 0.5, 0.3]
    sigma = 0.05
    W = np.tile([1 / sigma ** 2, 0, 1 / sigma ** 2], (nv, 1))
    out = []
    for t in range(90):
        ramp = np.clip((t - 10) / 20, 0, 1) * np.clip((80 - t) / 20, 0, 1)
        y = ph.U[rows] @ (a_true * ramp) + rng.normal(0, sigma, 2 * nv)
        a, nu, nis = est.step(Cq, y, W)
        out.append((ramp, a.copy()))
    ramps = np.array([o[0] for o in out])
    acts = np.array([o[1] for o in out])
    at_peak = acts[(ramps == 1)].mean(0)
    assert np.max(np.abs(at_peak - a_true)) < 0.05
    r = np.corrcoef(ramps, acts[:, 3])[0, 1]
    assert r > 0.95
    assert est.clip_count == 0


def test_box_least_squares_matches_scipy():
    from scipy.optimize import lsq_linear
    rng = np.random.default_rng(8)
    for _ in range(5):
        A = rng.normal(size=(60, 36)) @ np.diag(np.logspace(0, -3, 36))
        y = rng.normal(size=60)
        ref = lsq_linear(A, y, bounds=(0.0, 1.5), tol=1e-12, method="bvls").x
        got = box_least_squares(A.T @ A, A.T @ y, 0.0, 1.5)
        assert 0.5 * np.sum((A @ got - y) ** 2) <= 0.5 * np.sum((A @ ref - y) ** 2) + 1e-9
        assert got.min() >= 0.0 and got.max() <= 1.5


def test_box_least_squares_with_a_bound_per_variable_matches_scipy():
    from scipy.optimize import lsq_linear
    rng = np.random.default_rng(9)
    lo = np.where(rng.random(36) < 0.5, -0.1, 0.0)
    hi = rng.uniform(0.2, 1.5, 36)
    for _ in range(5):
        A = rng.normal(size=(60, 36)) @ np.diag(np.logspace(0, -3, 36))
        y = rng.normal(size=60)
        ref = lsq_linear(A, y, bounds=(lo, hi), tol=1e-12, method="bvls").x
        for x0 in (None, ref, np.zeros(36)):
            got = box_least_squares(A.T @ A, A.T @ y, lo, hi, x0=x0)
            assert 0.5 * np.sum((A @ got - y) ** 2) <= 0.5 * np.sum((A @ ref - y) ** 2) + 1e-9
            assert (got >= lo).all() and (got <= hi).all()
        assert (ref <= lo + 1e-9).any() and (ref >= hi - 1e-9).any()      # both bounds bind


def test_box_least_squares_warm_start_gives_the_same_minimiser():
    rng = np.random.default_rng(11)
    for _ in range(6):
        A = rng.normal(size=(80, 36)) @ np.diag(np.logspace(0, -2, 36))
        N = A.T @ A
        b = A.T @ rng.normal(size=80)
        cold = box_least_squares(N, b, 0.0, 1.5)
        for x0 in (cold, np.zeros(36), rng.uniform(0, 1.5, 36), np.full(36, 1.5)):
            warm = box_least_squares(N, b, 0.0, 1.5, x0=x0)
            assert np.allclose(warm, cold, atol=1e-8 * max(1.0, np.abs(cold).max()))


def test_sparsity_prior_suppresses_crosstalk_but_keeps_the_active_muscles(model):
    """The feed-forward's sparsity prior: motion the muscles cannot explain (an estimate error
    spread over the whole basis) no longer lights up inactive muscles, the active ones stay."""
    rng = np.random.default_rng(12)
    plain = ModalEstimator(model, 1 / 30, options=EstimatorOptions(sparsity=0.0))
    prior = ModalEstimator(model, 1 / 30)
    assert prior.o.sparsity > 0                      # on by default
    a_true = np.zeros(36)
    on = [3, 10, 20]
    a_true[on] = [0.8, 0.5, 0.4]
    off = np.setdiff1d(np.arange(36), on)
    leak_plain, leak_prior, err_prior = [], [], []
    for trial in range(5):
        q_true = model.S @ a_true
        # An estimate error of 3% of the motion (visible RMS), spread over the whole basis.
        d = rng.normal(size=model.k)
        d *= 0.03 * np.sqrt((q_true @ prior.Wd @ q_true) / (d @ prior.Wd @ d))
        q = q_true + d
        prior.reset()
        for _ in range(3):                           # a few frames: the log prior's linearisation settles
            a_map = prior.feedforward(q)
        a_ls = plain.feedforward(q)
        leak_plain.append(a_ls[off].sum())
        leak_prior.append(a_map[off].sum())
        err_prior.append(np.abs(a_map[on] - a_true[on]).max())
    assert np.mean(leak_prior) < 0.5 * np.mean(leak_plain), (leak_prior, leak_plain)
    assert max(err_prior) < 0.15, err_prior


def test_sparsity_prior_is_scale_equivariant_and_vanishes_on_exact_static_responses(model):
    rng = np.random.default_rng(13)
    # Scale-equivariant in a scale-free box (a ≥ 0); the default's relaxation bound −0.1 is absolute.
    est = ModalEstimator(model, 1 / 30, options=EstimatorOptions(feedforward_bounds=(0.0, 1.5)))
    q = model.S @ rng.uniform(0, 0.2, 36) + 0.02 * rng.normal(size=model.k)
    est.reset()
    a1 = est.feedforward(q)
    assert a1.max() < 0.7                            # the upper bound stays inactive at 2×
    est.reset()
    a2 = est.feedforward(2.0 * q)
    # Threshold λ = z σ̂ w scales with the data: twice the motion, twice the actuations.
    assert np.allclose(a2, 2.0 * a1, atol=1e-6 * max(1.0, np.abs(a2).max()))
    # An estimate that is exactly a static response has no unexplained part: σ̂ = 0, no prior.
    a_star = rng.uniform(0.0, 1.2, 36)
    est.reset()
    assert np.allclose(est.feedforward(model.S @ a_star), a_star, atol=0.02 * a_star.max())
    # ... and with the default bounds, relaxations (a < 0) included.
    a_star = rng.uniform(-0.1, 1.2, 36)
    default = ModalEstimator(model, 1 / 30)
    assert np.allclose(default.feedforward(model.S @ a_star), a_star, atol=0.02 * a_star.max())


def test_a_relaxed_muscle_is_recovered_under_the_prior_on_its_magnitude(model):
    """feed-forward "Relaxation": a muscle relaxing below its resting tone (a < 0) is found on
    the evidence a contraction needs; inactive muscles stay at rest in both directions."""
    from solver.actuators import ACTUATOR_INDEX
    rng = np.random.default_rng(15)
    relax = ModalEstimator(model, 1 / 30)
    pull = ModalEstimator(model, 1 / 30, options=EstimatorOptions(feedforward_bounds=(0.0, 1.5)))
    plain = ModalEstimator(model, 1 / 30, options=EstimatorOptions(sparsity=0.0))
    assert relax.o.feedforward_bounds[0] < 0                 # relaxation is on by default
    on = [ACTUATOR_INDEX[n] for n in ("frontalis_lateral_l", "frontalis_medial_l")]
    co = ACTUATOR_INDEX["corrugator_supercilii_l"]
    a_true = np.zeros(36)
    a_true[on], a_true[co] = 0.8, -0.08
    q_true = model.S @ a_true
    off = np.setdiff1d(np.arange(36), on + [co])
    for trial in range(4):
        d = rng.normal(size=model.k)
        q = q_true + d * 0.03 * np.sqrt((q_true @ relax.Wd @ q_true) / (d @ relax.Wd @ d))
        out = []
        for est in (relax, pull, plain):
            est.reset()
            for _ in range(3):
                a = est.feedforward(q)
            out.append(a)
        a_relax, a_pull, a_plain = out
        # (measured: −0.053 … −0.074 against the true −0.08)
        assert -0.1 - 1e-12 <= a_relax[co] < -0.04, a_relax[co]
        assert a_pull[co] == 0.0
        assert a_relax.min() >= -0.1 - 1e-12
        assert np.abs(a_relax[on] - 0.8).max() < 0.05
        # Inactive muscles: |a| summed over 33 of them, measured 0.01–0.05 (plain bounded LS 0.5–0.8).
        assert np.abs(a_relax[off]).sum() < 0.25 * np.abs(a_plain[off]).sum()


def test_parts_of_one_muscle_share_their_prior(model):
    """``sparsity_groups``: a part of an active muscle is recruited on less evidence; share 0 is the
    per-part prior; exact static responses are still recovered exactly; bad names are errors.

    Eight noise draws: on each, the shared prior recruits the small part more; on average it comes
    closer to the truth (one draw alone can overshoot: the modal basis, and so the noise's effect,
    differs slightly between machines' eigensolvers)."""
    from solver.actuators import ACTUATOR_INDEX, MUSCLE_PARTS
    orb, pal = ACTUATOR_INDEX["orbicularis_oculi_orbital_l"], ACTUATOR_INDEX["orbicularis_oculi_palpebral_l"]
    a_true = np.zeros(36)
    a_true[[orb, pal]] = [0.6, 0.05]
    q_true = model.S @ a_true
    errors = {"per_part": [], "shared": []}
    for seed in range(14, 22):
        rng = np.random.default_rng(seed)
        per_part = ModalEstimator(model, 1 / 30)
        shared = ModalEstimator(model, 1 / 30, options=EstimatorOptions(sparsity_groups=MUSCLE_PARTS))
        none = ModalEstimator(model, 1 / 30, options=EstimatorOptions(sparsity_groups=MUSCLE_PARTS,
                                                                     sparsity_group_share=0.0))
        d = rng.normal(size=model.k)
        q = q_true + d * 0.05 * np.sqrt((q_true @ shared.Wd @ q_true) / (d @ shared.Wd @ d))
        for est in (per_part, shared, none):
            for _ in range(5):
                a = est.feedforward(q)
            est.a_ff = a
        assert np.allclose(none.a_ff, per_part.a_ff)
        # (measured over these draws: palpebral 0.000–0.047 with a prior per part, 0.020–0.055 shared)
        assert shared.a_ff[pal] > per_part.a_ff[pal] + 0.005, (seed, shared.a_ff[pal], per_part.a_ff[pal])
        errors["per_part"].append(abs(per_part.a_ff[pal] - 0.05))
        errors["shared"].append(abs(shared.a_ff[pal] - 0.05))
    assert np.mean(errors["shared"]) < 0.7 * np.mean(errors["per_part"]), errors
    a_star = np.random.default_rng(14).uniform(0.0, 1.2, 36)
    shared.reset()
    assert np.allclose(shared.feedforward(model.S @ a_star), a_star, atol=0.02 * a_star.max())
    with pytest.raises(EstimationError, match="no actuator"):
        ModalEstimator(model, 1 / 30, options=EstimatorOptions(sparsity_groups=(("frontalis", "x"),)))
    with pytest.raises(EstimationError, match="share"):
        ModalEstimator(model, 1 / 30, options=EstimatorOptions(sparsity_groups=MUSCLE_PARTS,
                                                               sparsity_group_share=1.5))
