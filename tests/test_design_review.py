"""jm.review: the nominal loop's spectral radius against the loops built with NumPy from
the design's gains (LQG: the separation principle; conventional MPC: the unconstrained
law of eq. 187), the estimator's radius, the QP Hessian's condition number, target
singularity and the bounds at rest; and a study's design status in its summary."""

import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import plants, study

CASE = plants.quadruple_tank_case()
MODEL = CASE.model
NOISE = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
C = np.asarray(MODEL.C)


def radius(M):
    return np.max(np.abs(np.linalg.eigvals(M)))


def test_lqg_review_is_the_separation_principle():
    params = jm.lqg_design(MODEL, NOISE, C.T @ C, 0.1 * np.eye(2), 0.9)
    found = jm.review(params)
    Phi, Gamma, G, L = (np.asarray(M) for M in (MODEL.Phi, MODEL.Gamma, params.G, params.L))
    # Plant, estimate error and the innovation filter: eig(Φ − ΓG) ∪ eig(Φ − LC) ∪ {α}.
    want = max(radius(Phi - Gamma @ G), radius(Phi - L @ C), 0.9)
    np.testing.assert_allclose(found.closed_loop_radius, want, rtol=1e-9)
    np.testing.assert_allclose(found.estimator_radius, radius(Phi - L @ C), rtol=1e-12)
    assert found.status == jm.Status.SOLVED and found.targets_singular is False
    assert found.hessian_condition is None and found.bounds_hold_at_rest is None
    assert "stable" in found.report() and "SOLVED" in found.report()


def test_lqg_review_of_a_design_on_controlled_outputs_with_feedforward():
    """Example 1's CSTR with a measured disturbance fed forward: the review runs the loop
    at r = 0 and d = 0 (one setpoint, the concentration's), and the separation principle
    still gives its radius."""
    model = plants.cstr(measured="temperature")
    model = model._replace(Gamma_d=model.Gamma)
    Cr = np.asarray(model.Cr)
    params = jm.lqg_design(model, jm.Noise(1e-3 * np.eye(2), 1e-2 * np.eye(1)), Cr.T @ Cr, 1e-3 * np.eye(1), 0.7,
                           feedforward=True)
    found = jm.review(params)
    Phi, Gamma, G, L, Cm = (np.asarray(M) for M in (model.Phi, model.Gamma, params.G, params.L, model.C))
    want = max(radius(Phi - Gamma @ G), radius(Phi - L @ Cm), 0.7)
    np.testing.assert_allclose(found.closed_loop_radius, want, rtol=1e-9)


def test_mpc_review_is_the_unconstrained_law_of_eq_187():
    params = jm.mpc_design(MODEL, NOISE, 10, 3, np.eye(2), 0.1 * np.eye(2), np.eye(2), 0.8, CASE.u_bounds,
                           CASE.du_bounds, CASE.y_bounds)
    found = jm.review(params)
    g = jm.mpc_unconstrained_gains(params)
    Phi, Gamma, L = (np.asarray(M) for M in (MODEL.Phi, MODEL.Gamma, params.L))
    G_u, G_x, G_eta = (np.asarray(M) for M in (g.G_u, g.G_x, g.G_eta))
    a = 0.8
    # State (x, x̂, e_f, u(k−1)) at r = 0: e = C (x − x̂), e_f' = a e_f + (1 − a) e,
    # u = G_u u(k−1) − G_x x̂ + G_η e_f', x' = Φx + Γu, x̂' = Φx̂ + Γu + L e.
    n, m, r = 4, 2, 2
    E = np.hstack([C, -C, np.zeros((r, r + m))])                       # e
    Ef = np.hstack([np.zeros((r, 2 * n)), a * np.eye(r), np.zeros((r, m))]) + (1 - a) * E  # e_f'
    U = (G_u @ np.hstack([np.zeros((m, 2 * n + r)), np.eye(m)])
         - G_x @ np.hstack([np.zeros((n, n)), np.eye(n), np.zeros((n, r + m))]) + G_eta @ Ef)
    X = np.hstack([Phi, np.zeros((n, n + r + m))]) + Gamma @ U
    X_hat = np.hstack([np.zeros((n, n)), Phi, np.zeros((n, r + m))]) + Gamma @ U + L @ E
    loop = np.vstack([X, X_hat, Ef, U])
    np.testing.assert_allclose(found.closed_loop_radius, radius(loop), rtol=1e-8)
    P = params.prediction
    S_u, Lam = np.asarray(P.S_u), np.asarray(P.Lambda)
    W_E, W_U = np.asarray(params.weights.W_E), np.asarray(params.weights.W_U)
    H = 2 * (S_u.T @ W_E @ S_u + Lam.T @ W_U @ Lam)
    H_soft = np.block([[H, np.zeros((6, 1))], [np.zeros((1, 6)), 2e2 * np.ones((1, 1))]])  # slack weight 1e2
    np.testing.assert_allclose(found.hessian_condition, np.linalg.cond(H_soft), rtol=1e-6)
    assert found.bounds_hold_at_rest is True and found.targets_singular is None


def test_review_flags_singular_targets_bounds_off_rest_and_bad_calls():
    integrating = jm.LinearModel(np.diag([1.0, 0.5]), np.array([[1.0], [0.5]]), np.array([[1.0, 0.0]]))
    lqg = jm.lqg_design(integrating, jm.Noise(np.eye(2), np.eye(1)), np.eye(2), np.eye(1), 0.9)
    assert jm.review(lqg).targets_singular is False  # an integrator that the input moves has targets
    stuck = integrating._replace(Gamma=np.array([[0.0], [1.0]]))  # one that no input moves has none
    found = jm.review(jm.lqg_design(stuck, jm.Noise(np.eye(2), np.eye(1)), np.eye(2), np.eye(1), 0.9))
    assert found.targets_singular is True and found.status == jm.Status.SINGULAR
    assert "SINGULAR" in found.report()
    off = jm.state_space_mpc_design(MODEL, NOISE, 4, 1, C.T @ C, 0.1 * np.eye(2), None, 0.9,
                                    (0.5 * np.ones(2), np.ones(2)), CASE.du_bounds)
    assert jm.review(off).bounds_hold_at_rest is False
    with pytest.raises(ValueError, match="LQGParams"):
        jm.review(MODEL)


def test_study_carries_design_status_into_its_summary():
    lqg = jm.lqg_design(MODEL, NOISE, C.T @ C, 0.1 * np.eye(2), 0.9)
    res = study.run_study({"lqg": study.saturated(study.lqg_controller(lqg), CASE.u_bounds)}, MODEL, CASE.noise,
                          np.ones((10, 2)))
    assert int(res.design_status["lqg"]) == jm.Status.SOLVED
    row = [r for r in study.summarize(res).rows if r[1] == "design usable (fraction)"]
    assert row and row[0][2] == 1.0


def test_review_notes_tuning_outside_the_notes_ranges():
    """§4.2.1: p near the open-loop settling time (here the first k with the slowest
    mode, Φᵏ v, within 2%, by matrix powers), q ≤ 5, α and γ in 0.8–0.99. A design inside
    the ranges gets no note; one outside gets one a departure; an unstable plant gets the
    note that it has no settling time."""
    Phi = np.asarray(MODEL.Phi)
    values, vectors = np.linalg.eig(Phi)
    slow = vectors[:, np.argmax(np.abs(values))]
    settle = next(k for k in range(1, 1000) if np.linalg.norm(np.linalg.matrix_power(Phi, k) @ slow) <= 0.02)
    bounds = CASE.u_bounds, CASE.du_bounds, CASE.y_bounds
    inside = jm.mpc_design(MODEL, NOISE, settle, 3, np.eye(2), 0.1 * np.eye(2), None, 0.9, *bounds, gamma=0.9)
    assert jm.review(inside).notes == ()
    outside = jm.mpc_design(MODEL, NOISE, settle // 4, 8, np.eye(2), 0.1 * np.eye(2), None, 0.5, *bounds, gamma=0.5)
    notes = jm.review(outside).notes
    assert len(notes) == 4
    for word, note in zip(("alpha", "gamma", "q = 8", f"{settle} samples"), notes):
        assert word in note, (word, note)
    assert "note: q = 8" in jm.review(outside).report()
    plain = jm.lqg_design(MODEL, NOISE, C.T @ C, 0.1 * np.eye(2))
    assert any("switches the innovation bias off" in note for note in jm.review(plain).notes)
    reactor = plants.cstr()
    free = (np.full(1, -np.inf), np.full(1, np.inf))
    unstable = jm.mpc_design(reactor, jm.Noise(np.eye(2), np.eye(1)), 20, 3, np.eye(1), np.eye(1), None, 0.9,
                             free, free, free)
    assert any("does not settle on its own" in note for note in jm.review(unstable).notes)
