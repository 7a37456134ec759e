"""Kalman predictor/filter gains against scipy and python-control, the corrected
filter equations, the time-varying recursion, gradients and the separation principle."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

import jaxmpc as jm

from conftest import TOL, central_fd, random_dare_problem, rel_err


def _estimation_problem(rng, n, r, *, correlated=False, unstable=None):
    """(Phi, C, R1, R2, R12): dual of a random well-posed DARE."""
    unstable = bool(rng.integers(2)) if unstable is None else unstable
    A, B, Q, R, S = random_dare_problem(rng, n, r, unstable=unstable, cross=correlated)
    return A.T, B.T, Q, R, S


@pytest.mark.parametrize("n,r", [(1, 1), (3, 1), (4, 2), (8, 3), (12, 4)])
def test_predictor_matches_scipy_and_python_control(n, r):
    rng = np.random.default_rng(n * 10 + r)
    for i in range(6):
        Phi, C, R1, R2, R12 = _estimation_problem(rng, n, r, correlated=i % 2 == 1)
        L, P = jm.kalman_predictor(Phi, C, R1, R2, R12)
        P_ref = sla.solve_discrete_are(Phi.T, C.T, R1, R2, s=R12)
        V = C @ P_ref @ C.T + R2
        L_ref = (Phi @ P_ref @ C.T + (0 if R12 is None else R12)) @ np.linalg.inv(V)
        assert rel_err(P, P_ref) <= TOL[np.float64]["design"]
        assert rel_err(L, L_ref) <= TOL[np.float64]["design"] * 10
        if R12 is None:
            L_ctrl, P_ctrl, _ = control.dlqe(Phi, np.eye(n), C, R1, R2)
            assert rel_err(L, L_ctrl) <= TOL[np.float64]["design"] * 10
            assert rel_err(P, P_ctrl) <= TOL[np.float64]["design"]


def test_filter_is_corrected_eq55_and_satisfies_eq54(dtype):
    rng = np.random.default_rng(1)
    Phi, C, R1, R2, _ = _estimation_problem(rng, 4, 2)
    Lc, P1, P0 = jm.kalman_filter(*(M.astype(dtype) for M in (Phi, C, R1, R2)))
    P1_ref = sla.solve_discrete_are(Phi.T, C.T, R1, R2)
    Lc_ref = P1_ref @ C.T @ np.linalg.inv(C @ P1_ref @ C.T + R2)  # no Φ (eq. 55, corrected: docs/corrections.md)
    tol = TOL[dtype]["design"] * 10
    assert rel_err(P1, P1_ref) <= tol
    assert rel_err(Lc, Lc_ref) <= tol
    assert rel_err(P0, (np.eye(4) - Lc_ref @ C) @ P1_ref) <= tol
    P0 = np.asarray(P0, np.float64)
    assert rel_err(Phi @ P0 @ Phi.T + R1, P1_ref) <= tol  # eq. 54


def test_filter_with_correlated_noise_implies_predictor_gain():
    rng = np.random.default_rng(2)
    Phi, C, R1, R2, R12 = _estimation_problem(rng, 5, 2, correlated=True)
    sol = jm.solve_kalman_filter(Phi, C, R1, R2, R12)
    L_pred, _ = jm.kalman_predictor(Phi, C, R1, R2, R12)
    assert rel_err(sol.L, L_pred) <= 1e-9


def test_filter_estimate_is_conditional_mean_on_simulation():
    """x̂(k|k) from Lc has a smaller error covariance than x̂(k|k−1), matching P0 and P1."""
    rng = np.random.default_rng(3)
    Phi, C, R1, R2, _ = _estimation_problem(rng, 3, 1, unstable=False)
    Lc, P1, P0 = (np.asarray(M) for M in jm.kalman_filter(Phi, C, R1, R2))
    steps = 30000
    w = rng.multivariate_normal(np.zeros(3), R1, size=steps)
    v = rng.multivariate_normal(np.zeros(1), R2, size=steps)
    x = np.zeros(3)
    x_pred = np.zeros(3)
    e_pred, e_filt = [], []
    for k in range(steps):
        y = C @ x + v[k]
        x_filt = x_pred + Lc @ (y - C @ x_pred)
        e_pred.append(x - x_pred)
        e_filt.append(x - x_filt)
        x = Phi @ x + w[k]
        x_pred = Phi @ x_filt
    burn = 1000
    assert rel_err(np.cov(np.array(e_pred[burn:]).T), P1) < 0.05
    assert rel_err(np.cov(np.array(e_filt[burn:]).T), P0) < 0.05


def test_time_varying_recursion_matches_numpy_and_converges(dtype):
    rng = np.random.default_rng(4)
    Phi, C, R1, R2, R12 = _estimation_problem(rng, 4, 2, correlated=True)
    P = np.eye(4)
    Ls, Ps = [], [P]
    for _ in range(15):
        V = C @ P @ C.T + R2  # corrected eq. 49: P(k|k-1), not P∞
        L = (Phi @ P @ C.T + R12) @ np.linalg.inv(V)
        P = Phi @ P @ Phi.T + R1 - L @ V @ L.T
        Ls.append(L)
        Ps.append(P)
    L_seq, P_seq = jm.kalman_predictor_finite(*(M.astype(dtype) for M in (Phi, C, R1, R2, np.eye(4))),
                                              15, R12=R12.astype(dtype))
    assert L_seq.shape == (15, 4, 2) and P_seq.shape == (16, 4, 4)
    assert rel_err(L_seq, np.stack(Ls)) <= TOL[dtype]["design"] * 10
    assert rel_err(P_seq, np.stack(Ps)) <= TOL[dtype]["design"] * 10
    _, P_long = jm.kalman_predictor_finite(Phi, C, R1, R2, np.eye(4), 400, R12=R12)
    assert rel_err(P_long[-1], jm.kalman_predictor(Phi, C, R1, R2, R12)[1]) < 1e-9


def test_kalman_gain_gradient_matches_finite_differences():
    rng = np.random.default_rng(5)
    Phi, C, R1, R2, _ = _estimation_problem(rng, 4, 2)
    W = rng.normal(size=(4, 2))

    def loss(Phi, R1, R2):
        sol = jm.solve_kalman_predictor(Phi, C, R1, R2)
        return jnp.sum(W * sol.L) + jnp.trace(sol.P)

    args = (Phi, R1, R2)
    grads = jax.grad(loss, argnums=(0, 1, 2))(*args)
    for i, g in enumerate(grads):
        D = rng.normal(size=args[i].shape)
        if i > 0:
            D = D + D.T
        fd = central_fd(loss, args, i, D)
        assert abs(float(jnp.sum(g * D)) - fd) <= TOL[np.float64]["grad"] * max(abs(fd), 1.0)


def test_undetectable_pair_is_flagged():
    # A mode at 1.2 that C does not see: no stabilising predictor.
    Phi = np.diag([1.2, 0.5])
    C = np.array([[0.0, 1.0]])
    sol = jm.solve_kalman_predictor(Phi, C, np.eye(2), np.eye(1))
    assert int(sol.status) == jm.Status.NOT_STABILIZABLE
    with pytest.raises(np.linalg.LinAlgError):
        jm.kalman_predictor(Phi, C, np.eye(2), np.eye(1))


def test_separation_principle():
    """Eigenvalues of plant + observer (eqs. 58–60, in (x, x̂) coordinates) equal
    eig(Φ − ΓG) ∪ eig(Φ − LC) (eq. 64), and eq. 63 has the same spectrum."""
    rng = np.random.default_rng(6)
    for n, m, r in [(3, 1, 1), (5, 2, 2), (6, 2, 3)]:
        A, B, Q, R, _ = random_dare_problem(rng, n, m, unstable=True)
        C = rng.normal(size=(r, n))
        G, _ = jm.lqr(A, B, Q, R)
        L, _ = jm.kalman_predictor(A, C, np.eye(n), 0.1 * np.eye(r))
        G, L = np.asarray(G), np.asarray(L)
        # x(k+1) = Φx − ΓG x̂;  x̂(k+1) = Φx̂ − ΓG x̂ + L C (x − x̂)
        plant_observer = np.block([[A, -B @ G], [L @ C, A - B @ G - L @ C]])
        union = np.concatenate([np.linalg.eigvals(A - B @ G), np.linalg.eigvals(A - L @ C)])
        eq63 = np.asarray(jm.lqg_closed_loop(A, B, C, G, L))
        for M in (plant_observer, eq63):
            ev = np.linalg.eigvals(M)
            dist = np.abs(ev[:, None] - union[None, :])
            assert np.max(np.min(dist, axis=1)) < 1e-7
            assert np.max(np.min(dist, axis=0)) < 1e-7
        rho = float(jm.spectral_radius(jnp.asarray(eq63)))
        assert abs(rho - np.max(np.abs(union))) < 1e-6


def test_bad_kalman_input():
    with pytest.raises(ValueError, match="R2 must have shape"):
        jm.kalman_predictor(np.eye(2), np.ones((1, 2)), np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="C must have 2 dimensions"):
        jm.kalman_predictor(np.eye(2), np.ones(2), np.eye(2), np.eye(1))
    with pytest.raises(ValueError, match="R1 must be symmetric"):
        jm.kalman_predictor(np.eye(2), np.ones((1, 2)), np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(1))
