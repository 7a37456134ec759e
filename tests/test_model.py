"""Models: zero-order hold against scipy, noise descriptions, disturbance augmentation."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

import jaxmpc as jm
from jaxmpc.plants import quadruple_tank

from conftest import TOL, rel_err


def test_c2d_matches_scipy(dtype):
    rng = np.random.default_rng(0)
    for n, m, d in [(1, 1, 1), (3, 2, 1), (6, 2, 2)]:
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, m))
        Bd = rng.normal(size=(n, d))
        C = rng.normal(size=(2, n))
        dt = 0.3
        Ad, Bd_all, *_ = scipy.signal.cont2discrete((A, np.hstack([B, Bd]), C, np.zeros((2, m + d))),
                                                    dt, method="zoh")
        model = jm.c2d(*(M.astype(dtype) for M in (A, B, C)), dt, Bd=Bd.astype(dtype))
        assert model.Phi.dtype == dtype
        tol = TOL[dtype]["design"] * 10
        assert rel_err(model.Phi, Ad) <= tol
        assert rel_err(model.Gamma, Bd_all[:, :m]) <= tol
        assert rel_err(model.Gamma_d, Bd_all[:, m:]) <= tol


def test_expm_matches_scipy_across_norms_and_differentiates(dtype):
    """The one-branch [13/13] Padé expm (c2d's) equals scipy's from a zero matrix to
    1-norms needing several squarings, in both dtypes; its gradient equals central
    differences; past θ13 · 2^16 it gives NaN, not a wrong matrix."""
    import jax
    from jaxmpc import _linalg

    expm = jax.jit(_linalg.expm)
    rng = np.random.default_rng(8)
    for n in (1, 3, 7):
        for scale in (0.0, 1e-6, 0.1, 1.0, 5.0, 20.0):
            M = scale * rng.normal(size=(n, n))
            assert rel_err(expm(M.astype(dtype)), scipy.linalg.expm(M)) <= TOL[dtype]["design"] * 100, (n, scale)
    direction = np.array([[0.0, 1.0], [-2.0, -0.3]])
    value = lambda t: float(np.sum(scipy.linalg.expm(t * direction)))  # noqa: E731
    grad = jax.jit(jax.grad(lambda t: expm(t * direction).sum()))(1.3)
    assert abs(float(grad) - (value(1.3 + 1e-6) - value(1.3 - 1e-6)) / 2e-6) <= 1e-6
    assert np.all(np.isnan(np.asarray(expm(np.eye(2) * 1e7))))


def test_noise_from_innovations_is_covariance_of_stacked_noise():
    """w = L e, v = e: Cov([w; v]) = [L; I] Ve [L; I]ᵀ gives R1, R12, R2 (eqs. 14–16, corrected)."""
    rng = np.random.default_rng(1)
    L = rng.normal(size=(3, 2))
    F = rng.normal(size=(2, 2))
    Ve = F @ F.T + np.eye(2)
    noise = jm.noise_from_innovations(L, Ve)
    M = np.vstack([L, np.eye(2)])
    joint = M @ Ve @ M.T
    np.testing.assert_allclose(noise.R1, joint[:3, :3], rtol=1e-12)
    np.testing.assert_allclose(noise.R12, joint[:3, 3:], rtol=1e-12)
    np.testing.assert_allclose(noise.R2, joint[3:, 3:], rtol=1e-12)


def test_noise_from_disturbance():
    rng = np.random.default_rng(2)
    Gd = rng.normal(size=(3, 2))
    Qd = np.diag([0.5, 2.0])
    d = rng.multivariate_normal(np.zeros(2), Qd, size=200000)
    noise = jm.noise_from_disturbance(Gd, Qd, np.eye(1))
    assert rel_err(noise.R1, np.cov((d @ Gd.T).T)) < 0.02
    assert noise.R12 is None


def _observable(Phi, C):
    n = Phi.shape[0]
    O = np.vstack([C @ np.linalg.matrix_power(Phi, k) for k in range(n)])
    return np.linalg.matrix_rank(O) == n


@pytest.mark.parametrize("kind", ["output", "input", "disturbance"])
def test_bias_augmentations_are_structured_and_observable(kind):
    model = quadruple_tank()
    model = model._replace(Gamma_d=model.Gamma[:, ::-1] * 0.5)
    noise = jm.Noise(0.01 * jnp.eye(4), 1e-3 * jnp.eye(2))
    aug = {"output": lambda: jm.output_bias(model, noise, 1e-3),
           "input": lambda: jm.input_bias(model, noise, 1e-3),
           "disturbance": lambda: jm.disturbance_bias(model, noise, 1e-3)}[kind]()
    n, s, t = aug.sizes
    assert (n, s + t) == (4, 2)
    Phi_a, Gamma_a, C_a = (np.asarray(M) for M in aug.model[:3])
    Gamma_beta = {"output": np.zeros((4, 0)), "input": np.asarray(model.Gamma),
                  "disturbance": np.asarray(model.Gamma_d)}[kind]
    C_eta = np.eye(2) if kind == "output" else np.zeros((2, 0))
    expected_Phi = np.block([[np.asarray(model.Phi), Gamma_beta, np.zeros((4, t))],
                             [np.zeros((s, 4)), np.eye(s), np.zeros((s, t))],
                             [np.zeros((t, 4 + s)), np.eye(t)]])
    np.testing.assert_array_equal(Phi_a, expected_Phi)
    np.testing.assert_array_equal(Gamma_a, np.vstack([model.Gamma, np.zeros((2, 2))]))
    np.testing.assert_array_equal(C_a, np.hstack([model.C, np.zeros((2, s)), C_eta]))
    assert _observable(Phi_a, C_a)
    R1a = np.asarray(aug.noise.R1)
    np.testing.assert_allclose(R1a[4:, 4:], 1e-3 * np.eye(2))
    # The augmented predictor exists (detectable augmented pair): the integrating
    # disturbance states are estimated.
    sol = jm.solve_kalman_predictor(*aug.model[:1], aug.model.C, aug.noise.R1, aug.noise.R2)
    assert int(sol.status) == jm.Status.SOLVED
    x, beta, eta = aug.split_state(jnp.arange(6.0))
    assert (x.shape, beta.shape, eta.shape) == ((4,), (s,), (t,))


def test_augmentation_rejects_more_states_than_outputs():
    model = quadruple_tank()
    noise = jm.Noise(jnp.eye(4), jnp.eye(2))
    with pytest.raises(ValueError, match=r"2 input-side \+ 2 output-side = 4.*measured outputs \(2\)"):
        jm.augment(model, noise, model.Gamma, jnp.eye(2), jnp.eye(2), jnp.eye(2))
    wide = model._replace(Gamma=jnp.hstack([model.Gamma, model.Gamma[:, :1]]))
    with pytest.raises(ValueError, match="pass `columns`"):
        jm.input_bias(wide, noise, 1.0)
    aug = jm.input_bias(wide, noise, 1.0, columns=[0, 1])
    assert aug.sizes == (4, 2, 0)


def test_model_validation_names_the_argument():
    with pytest.raises(ValueError, match="model.C must have 4 columns"):
        jm.output_bias(jm.LinearModel(np.eye(4), np.ones((4, 1)), np.ones((2, 3))),
                       jm.Noise(np.eye(4), np.eye(2)), 1.0)
    with pytest.raises(ValueError, match="dt must be positive"):
        jm.c2d(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), 0.0)


def test_float64_warning_when_x64_is_off():
    import subprocess
    import sys
    code = ("import warnings, numpy as np, jaxmpc as jm\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    jm.dlyap(0.5 * np.eye(2), np.eye(2)); jm.dlyap(0.5 * np.eye(2), np.eye(2))\n"
            "print(sum('64-bit mode' in str(x.message) for x in w))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"


def test_models_from_and_to_python_control_and_scipy_systems():
    """from_system: a continuous python-control system discretised as control.c2d does,
    a discrete one (python-control, scipy.signal) taken as it is, and its step response
    (NumPy loop of the model) equal to control.step_response; to_system back; a system
    with feedthrough, a continuous one without dt and a foreign model in a design are
    refused with the way to convert."""
    import control
    import scipy.signal

    rng = np.random.default_rng(2)
    A = rng.normal(size=(3, 3)) - 3 * np.eye(3)
    B, C = rng.normal(size=(3, 2)), rng.normal(size=(1, 3))
    continuous = control.ss(A, B, C, np.zeros((1, 2)))
    model = jm.from_system(continuous, 0.1)
    reference = control.c2d(continuous, 0.1)
    for got, want in zip(model[:3], (reference.A, reference.B, reference.C)):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    discrete = jm.from_system(reference)
    np.testing.assert_allclose(discrete.Phi, reference.A, rtol=0, atol=0)
    steps = 30
    T, response = control.step_response(reference, T=np.arange(steps) * 0.1, input=0)
    x, ys = np.zeros(3), []
    for _ in range(steps):
        ys.append(np.asarray(discrete.C) @ x)
        x = np.asarray(discrete.Phi) @ x + np.asarray(discrete.Gamma)[:, 0]
    np.testing.assert_allclose(np.ravel(ys), np.ravel(response), rtol=1e-9, atol=1e-12)
    sampled = jm.from_system(scipy.signal.StateSpace(reference.A, reference.B, reference.C, reference.D, dt=0.1))
    np.testing.assert_allclose(sampled.Gamma, reference.B, rtol=0, atol=0)
    back = jm.to_system(model, 0.1)
    assert isinstance(back, control.StateSpace) and back.dt == 0.1
    np.testing.assert_allclose(back.A, model.Phi, rtol=0, atol=0)
    assert jm.to_system(model, 0.1, kind="scipy").dt == 0.1
    with pytest.raises(ValueError, match="direct feedthrough"):
        jm.from_system(control.ss(A, B, C, np.ones((1, 2))), 0.1)
    with pytest.raises(ValueError, match="continuous: give dt"):
        jm.from_system(continuous)
    with pytest.raises(ValueError, match=r"convert it with jm.from_system"):
        jm.lqg_design(reference, jm.Noise(np.eye(3), np.eye(1)), np.eye(3), np.eye(2))
