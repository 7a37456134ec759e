"""Linear models, noise descriptions, discretisation and disturbance augmentation.

Linear models and noise descriptions (notes §2, eqs. 1–16), zero-order-hold
discretisation, and the disturbance augmentation of §3.5.2 (eqs. 104–109).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._compile import jit
from ._linalg import expm, mm
from .status import Status

__all__ = ["augment", "AugmentedModel", "c2d", "disturbance_bias", "disturbance_status", "from_system", "input_bias",
           "LinearModel", "Noise", "noise_from_disturbance", "noise_from_innovations", "output_bias", "to_system"]


class LinearModel(NamedTuple):
    """x(k+1) = Φ x(k) + Γ u(k) + Γd d(k),  y(k) = C x(k) + v(k)  (eqs. 1–2, 6–7).

    ``Cr`` is the matrix of controlled outputs y_r = Cr x (§2.1, Example 1); ``None``
    means the controlled outputs are the measured ones. ``Gamma_d`` is ``None`` when
    the model has no disturbance input.

    Attributes
    ----------
    Phi : (n, n) array
        State transition matrix Φ.
    Gamma : (n, m) array
        Input matrix Γ.
    C : (r, n) array
        Measurement matrix.
    Gamma_d : (n, n_d) array or None
        Disturbance input matrix Γd.
    Cr : (r_c, n) array or None
        Controlled outputs z = C_r x.
    """

    Phi: jax.Array
    Gamma: jax.Array
    C: jax.Array
    Gamma_d: jax.Array | None = None
    Cr: jax.Array | None = None

    @property
    def n(self) -> int:
        """The number of states."""
        return self.Phi.shape[-1]

    @property
    def m(self) -> int:
        """The number of inputs."""
        return self.Gamma.shape[-1]

    @property
    def r(self) -> int:
        """The number of measured outputs."""
        return self.C.shape[-2]

    @property
    def controlled(self) -> jax.Array:
        """The controlled-output matrix: ``Cr`` if given, else ``C``."""
        return self.C if self.Cr is None else self.Cr


class Noise(NamedTuple):
    """Covariances R1 = E[w wᵀ], R2 = E[v vᵀ], R12 = E[w vᵀ] (eqs. 3–5); R12 = None means 0.

    Attributes
    ----------
    R1 : (n, n) array
        Process noise covariance.
    R2 : (r, r) array
        Measurement noise covariance.
    R12 : (n, r) array or None
        Cross covariance; None is zero.
    """

    R1: jax.Array
    R2: jax.Array
    R12: jax.Array | None = None


def _is_system(obj) -> bool:
    """Whether ``obj`` looks like a python-control or scipy.signal state-space system."""
    return all(hasattr(obj, key) for key in ("A", "B", "C", "D")) and not isinstance(obj, LinearModel)


def from_system(system, dt=None, Cr=None) -> LinearModel:
    """Convert a python-control or ``scipy.signal`` state-space system to a :class:`LinearModel`.

    A :class:`LinearModel` from a python-control ``StateSpace`` or a ``scipy.signal``
    state-space system (``StateSpace``, ``dlti``), neither of them a dependency. A
    discrete system (its ``dt`` a positive number or True) is taken as it is; a
    continuous one (``dt`` 0 or None) is discretised by zero-order hold with the sample
    time ``dt`` (:func:`c2d`). D must be zero: the models of the notes (eqs. 1–2) have no
    direct feedthrough. ``Cr`` optionally names controlled outputs.

    Parameters
    ----------
    system : control.StateSpace or scipy.signal.StateSpace or scipy.signal.dlti
        The system, continuous or discrete, with D = 0.
    dt : float, optional
        Sample time for a continuous system (required there); for a discrete one it must
        agree with the system's own.
    Cr : (r_c, n) array_like, optional
        Controlled outputs.

    Returns
    -------
    LinearModel
        The discrete model.
    """
    if not _is_system(system):
        raise ValueError(f"system must be a python-control or scipy.signal state-space system (with A, B, C, D), "
                         f"got {type(system).__name__}")
    A, B, C, D = (np.atleast_2d(np.asarray(getattr(system, key), dtype=float)) for key in ("A", "B", "C", "D"))
    if D.size and np.any(D != 0):
        raise ValueError("system has a direct feedthrough (D ≠ 0); jaxmpc's models have none (eqs. 1–2)")
    own = getattr(system, "dt", None)
    discrete = own is True or (own is not None and own is not False and float(own) > 0)
    if discrete:
        if dt is not None and own is not True and not np.isclose(float(dt), float(own)):
            raise ValueError(f"dt={dt} disagrees with the discrete system's own sample time {own}")
        return LinearModel(A, B, C, None, None if Cr is None else np.asarray(Cr, float))
    if dt is None:
        raise ValueError("system is continuous: give dt, the sample time of its zero-order-hold discretisation")
    return c2d(A, B, C, dt, Cr=Cr)


def to_system(model: LinearModel, dt=True, kind: str = "control"):
    """Convert ``model`` to a python-control or ``scipy.signal`` discrete state-space system.

    The discrete state-space system of ``model`` (Φ, Γ, C, D = 0) with sample time
    ``dt`` (True: unspecified), as a python-control ``StateSpace`` (``kind="control"``) or a
    ``scipy.signal.StateSpace`` (``kind="scipy"``).

    Parameters
    ----------
    model : LinearModel
        The model to convert.
    dt : float or True, optional
        Sample time; True leaves it unspecified.
    kind : {"control", "scipy"}
        Which library's system to build (that library must be installed).

    Returns
    -------
    control.StateSpace or scipy.signal.StateSpace
        The discrete system (Φ, Γ, C, 0).
    """
    if not isinstance(model, LinearModel):
        raise ValueError(f"model must be a LinearModel, got {type(model).__name__}")
    Phi, Gamma, C = (np.asarray(M, dtype=float) for M in model[:3])
    D = np.zeros((C.shape[0], Gamma.shape[1]))
    if kind == "control":
        import control

        return control.ss(Phi, Gamma, C, D, dt)
    if kind == "scipy":
        import scipy.signal

        return scipy.signal.StateSpace(Phi, Gamma, C, D, dt=dt)
    raise ValueError(f"kind must be 'control' or 'scipy', got {kind!r}")


def validate_model(model: LinearModel, name: str = "model") -> LinearModel:
    """Check shapes and finiteness of a :class:`LinearModel`; return it as JAX arrays."""
    if not isinstance(model, LinearModel):
        hint = (": convert it with jm.from_system(system, dt) (python-control and scipy.signal systems)"
                if _is_system(model) else "")
        raise ValueError(f"{name} must be a LinearModel, got {type(model).__name__}{hint}")
    dtype = _checks.common_dtype(*model)
    Phi, Gamma, C = _checks.state_space((f"{name}.Phi", f"{name}.Gamma", f"{name}.C"),
                                        model.Phi, model.Gamma, model.C, dtype)
    n = Phi.shape[0]
    Gamma_d = Cr = None
    if model.Gamma_d is not None:
        Gamma_d = _checks.as_array(f"{name}.Gamma_d", model.Gamma_d, dtype, ndim=2)
        if Gamma_d.shape[0] != n:
            raise ValueError(f"{name}.Gamma_d must have {n} rows, got shape {Gamma_d.shape}")
    if model.Cr is not None:
        Cr = _checks.as_array(f"{name}.Cr", model.Cr, dtype, ndim=2)
        if Cr.shape[1] != n:
            raise ValueError(f"{name}.Cr must have {n} columns, got shape {Cr.shape}")
    return LinearModel(Phi, Gamma, C, Gamma_d, Cr)


def validate_noise(noise: Noise, n: int, r: int, name: str = "noise", dtype=None) -> Noise:
    """Check that R1 (n×n) and R2 (r×r) are symmetric and positive semi-definite and R12 is n×r.

    Cast to ``dtype`` (default: the covariances' common dtype).
    """
    if not isinstance(noise, Noise):
        raise ValueError(f"{name} must be a Noise, got {type(noise).__name__}")
    dtype = _checks.common_dtype(*noise) if dtype is None else dtype
    R1 = _checks.weight(f"{name}.R1", noise.R1, n, dtype)
    R2 = _checks.weight(f"{name}.R2", noise.R2, r, dtype)
    R12 = None
    if noise.R12 is not None:
        R12 = _checks.as_array(f"{name}.R12", noise.R12, dtype, ndim=2)
        _checks.check_shape(f"{name}.R12", R12, (n, r))
    return Noise(R1, R2, R12)


def noise_from_disturbance(Gamma_d, Qd, R2) -> Noise:
    """W = Γd d with Cov[d] = Qd: R1 = Γd Qd Γdᵀ, R12 = 0 (eqs. 8–9).

    Parameters
    ----------
    Gamma_d : (n, n_d) array_like
        Disturbance input matrix.
    Qd : (n_d, n_d) array_like
        Covariance of the disturbance d.
    R2 : (r, r) array_like
        Measurement noise covariance.

    Returns
    -------
    Noise
        (Γd Qd Γdᵀ, R2, None).
    """
    Gamma_d, Qd, R2 = (jnp.asarray(a) for a in (Gamma_d, Qd, R2))
    return Noise(mm(mm(Gamma_d, Qd), Gamma_d.T), R2, None)


def noise_from_innovations(L, Ve) -> Noise:
    """Noise of the innovations form (10–11): R1 = L Ve Lᵀ, R12 = L Ve, R2 = Ve.

    Eqs. 14–16, with eq. 14 corrected (printed: L Veᵀ L; docs/corrections.md).

    Parameters
    ----------
    L : (n, r) array_like
        Gain of the innovations form.
    Ve : (r, r) array_like
        Covariance of the innovations e.

    Returns
    -------
    Noise
        (L Ve Lᵀ, Ve, L Ve).
    """
    L, Ve = jnp.asarray(L), jnp.asarray(Ve)
    return Noise(mm(mm(L, Ve), L.T), Ve, mm(L, Ve))


@jit(level=0, one_problem=True)
def _zoh(A, B, Bd, dt):
    """(Φ, Γ, Γd) of expm([[A, B, Bd], [0, 0, 0]]·dt), Γd None where Bd is: one compiled program for an eager call."""
    inputs = B if Bd is None else jnp.concatenate([B, Bd], axis=1)
    n, k, m = A.shape[0], inputs.shape[1], B.shape[1]
    block = jnp.zeros((n + k, n + k), A.dtype).at[:n, :n].set(A).at[:n, n:].set(inputs)
    E = expm(block * dt)
    return E[:n, :n], E[:n, n:n + m], None if Bd is None else E[:n, n + m:]


def c2d(A, B, C, dt, Bd=None, Cr=None) -> LinearModel:
    """Zero-order-hold discretisation of dx/dt = A x + B u + Bd d, y = C x.

    [[Φ, Γ, Γd], [0, I, 0], [0, 0, I]] = expm([[A, B, Bd], [0, 0, 0], [0, 0, 0]]·dt),
    the same result as ``scipy.signal.cont2discrete(..., method='zoh')``.

    Parameters
    ----------
    A, B, C : array_like
        Continuous-time matrices, (n, n), (n, m) and (r, n).
    dt : float
        Sample time, positive.
    Bd : (n, n_d) array_like, optional
        Continuous disturbance input.
    Cr : (r_c, n) array_like, optional
        Controlled outputs.

    Returns
    -------
    LinearModel
        The discrete model (Φ, Γ, C, Γd, C_r).
    """
    dtype = _checks.common_dtype(A, B, C, Bd, Cr)
    A, B, C = _checks.state_space(("A", "B", "C"), A, B, C, dtype)
    n = A.shape[0]
    if _checks.is_concrete(dt) and not float(dt) > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if Bd is not None:
        Bd = _checks.as_array("Bd", Bd, dtype, ndim=2)
        if Bd.shape[0] != n:
            raise ValueError(f"Bd must have {n} rows, got shape {Bd.shape}")
    dt = np.asarray(dt, dtype) if _checks.is_concrete(dt) else jnp.asarray(dt, dtype)
    Phi, Gamma, Gamma_d = _zoh(A, B, Bd, dt)
    Cr = None if Cr is None else _checks.as_array("Cr", Cr, dtype, ndim=2)
    return LinearModel(Phi, Gamma, C, Gamma_d, Cr)


class AugmentedModel(NamedTuple):
    """The model (104–107) augmented with integrated disturbances, as (108–109).

    x_a = [x; β; η],  Φa = [[Φ, Γβ, 0], [0, I, 0], [0, 0, I]],  Γua = [Γ; 0],
    Ca = [C, 0, Cη],  R1a = blkdiag(R1, Qβ, Qη),  R12a = [R12; 0],  R2a = R2.
    ``Gamma_beta`` (n×s) and ``C_eta`` (r×t) are kept for the targets of eqs. 114–115;
    s and t are read from their shapes.

    Attributes
    ----------
    model : LinearModel
        The augmented model (Φa, Γa, Ca of eqs. 108–109).
    noise : Noise
        The augmented covariances (R1a, R2a, R12a).
    Gamma_beta : (n, s) array
        How the input-side disturbances β enter the plant states.
    C_eta : (r, t) array
        How the output-side disturbances η enter the measurements.
    """

    model: LinearModel
    noise: Noise
    Gamma_beta: jax.Array
    C_eta: jax.Array

    @property
    def sizes(self) -> tuple[int, int, int]:
        """(n, s, t): the numbers of plant states, input and output disturbance states."""
        s, t = self.Gamma_beta.shape[-1], self.C_eta.shape[-1]
        return self.model.n - s - t, s, t

    def split_state(self, xa):
        """(x, β, η) from an augmented state vector."""
        n, s, _ = self.sizes
        return xa[..., :n], xa[..., n:n + s], xa[..., n + s:]


def disturbance_status(model: AugmentedModel) -> jax.Array:
    """Tell whether a disturbance model's states can be told apart from the plant's.

    ``Status.SOLVED`` where the disturbance states are told apart from the plant's at
    steady state, rank [I − Φ, −Γβ, 0; C, 0, Cη] = n + s + t (which, with (Φ, C)
    detectable, makes the augmented model of eqs. 108–109 detectable), else
    ``Status.NOT_STABILIZABLE``. An output bias on an integrating plant fails it: no
    measurement separates the level from the bias, so a Kalman gain cannot estimate
    both; an input bias there passes.

    Parameters
    ----------
    model : AugmentedModel
        A disturbance model.

    Returns
    -------
    int array
        ``Status.SOLVED`` or ``Status.NOT_STABILIZABLE``.
    """
    n, s, t = model.sizes
    Phi, C = model.model.Phi[:n, :n], model.model.C[:, :n]
    dtype = Phi.dtype
    r = C.shape[0]
    M = jnp.block([[jnp.eye(n, dtype=dtype) - Phi, -model.Gamma_beta, jnp.zeros((n, t), dtype)],
                   [C, jnp.zeros((r, s), dtype), model.C_eta]])
    sv = jnp.linalg.svd(M, compute_uv=False)
    full = sv[-1] > jnp.sqrt(jnp.finfo(dtype).eps) * jnp.maximum(sv[0], 1.0)
    return jnp.where(full, Status.SOLVED, Status.NOT_STABILIZABLE).astype(jnp.int32)


def augment(model: LinearModel, noise: Noise, Gamma_beta, C_eta, Q_beta, Q_eta) -> AugmentedModel:
    """Augment ``model`` with s input-side (β) and t output-side (η) random-walk disturbances (eqs. 104–109).

    Pass a matrix with zero columns to omit either kind.

    The extra states must be observable, so s + t may not exceed the number of
    measured outputs r (notes, after eq. 107).

    Parameters
    ----------
    model : LinearModel
        The plant model.
    noise : Noise
        The plant's covariances.
    Gamma_beta : (n, s) array_like
        Input-side disturbance matrix Γβ.
    C_eta : (r, t) array_like
        Output-side disturbance matrix Cη.
    Q_beta : (s, s) array_like
        Covariance of the β random walk's increments.
    Q_eta : (t, t) array_like
        Covariance of the η random walk's increments.

    Returns
    -------
    AugmentedModel
        The model of eqs. 108–109.
    """
    model = validate_model(model)
    n, m, r = model.n, model.m, model.r
    noise = validate_noise(noise, n, r)
    dtype = model.Phi.dtype
    Gamma_beta = _checks.as_array("Gamma_beta", Gamma_beta, dtype, ndim=2)
    C_eta = _checks.as_array("C_eta", C_eta, dtype, ndim=2)
    s, t = Gamma_beta.shape[1], C_eta.shape[1]
    if Gamma_beta.shape[0] != n:
        raise ValueError(f"Gamma_beta must have {n} rows, got shape {Gamma_beta.shape}")
    if C_eta.shape[0] != r:
        raise ValueError(f"C_eta must have {r} rows, got shape {C_eta.shape}")
    if s + t > r:
        raise ValueError(
            f"the augmented disturbance states ({s} input-side + {t} output-side = {s + t}) "
            f"may not outnumber the measured outputs ({r}): they would not be observable"
        )
    Q_beta = _checks.as_array("Q_beta", Q_beta, dtype, ndim=2)
    _checks.check_shape("Q_beta", Q_beta, (s, s))
    _checks.check_symmetric("Q_beta", Q_beta)
    Q_eta = _checks.as_array("Q_eta", Q_eta, dtype, ndim=2)
    _checks.check_shape("Q_eta", Q_eta, (t, t))
    _checks.check_symmetric("Q_eta", Q_eta)

    na = n + s + t
    Phi_a = jnp.eye(na, dtype=dtype).at[:n, :n].set(model.Phi).at[:n, n:n + s].set(Gamma_beta)
    Gamma_a = jnp.zeros((na, m), dtype).at[:n].set(model.Gamma)
    C_a = jnp.concatenate([model.C, jnp.zeros((r, s), dtype), C_eta], axis=1)
    pad = lambda M: None if M is None else jnp.zeros((na, M.shape[1]), dtype).at[:n].set(M)  # noqa: E731
    Cr_a = None if model.Cr is None else jnp.concatenate(
        [model.Cr, jnp.zeros((model.Cr.shape[0], s + t), dtype)], axis=1)
    R1_a = jax.scipy.linalg.block_diag(noise.R1, Q_beta, Q_eta)
    aug_model = LinearModel(Phi_a, Gamma_a, C_a, pad(model.Gamma_d), Cr_a)
    aug_noise = Noise(R1_a, noise.R2, pad(noise.R12))
    return AugmentedModel(aug_model, aug_noise, Gamma_beta, C_eta)


def _variance_matrix(name, sigma2, size, dtype):
    """σ² I (a scalar) or diag(σ²) (a vector of ``size``).

    Concrete variances must be finite and non-negative (traced ones, tuning knobs, are the
    caller's to keep so).
    """
    if _checks.is_concrete(sigma2):
        values = np.asarray(sigma2, dtype=float)
        if not np.all(np.isfinite(values)) or np.any(values < 0):
            raise ValueError(f"{name} must be finite and non-negative (a variance), got {values.tolist()}")
    sigma2 = jnp.asarray(sigma2, dtype)
    if sigma2.ndim == 0:
        return sigma2 * jnp.eye(size, dtype=dtype)
    if sigma2.shape != (size,):
        raise ValueError(f"{name} must be a scalar or a vector of length {size}, got shape {sigma2.shape}")
    return jnp.diag(sigma2)


def _select_columns(name, M, columns, r):
    if columns is None:
        if M.shape[1] > r:
            raise ValueError(
                f"{name} has {M.shape[1]} columns but only {r} outputs are measured: pass "
                f"`columns` to choose at most {r} linearly independent columns"
            )
        return M
    return M[:, list(columns)]


def output_bias(model: LinearModel, noise: Noise, sigma2) -> AugmentedModel:
    """Output-bias model: Γβ = 0, Cη = I, Qη = σ² I (§3.5.2).

    Parameters
    ----------
    model : LinearModel
        The plant model.
    noise : Noise
        The plant's covariances.
    sigma2 : float or (r,) array_like
        Variance of the bias increments, one per output or shared.

    Returns
    -------
    AugmentedModel
        The output-bias model (t = r).
    """
    model = validate_model(model)
    dtype, n, r = model.Phi.dtype, model.n, model.r
    return augment(model, noise, jnp.zeros((n, 0), dtype), jnp.eye(r, dtype=dtype),
                   jnp.zeros((0, 0), dtype), _variance_matrix("sigma2", sigma2, r, dtype))


def input_bias(model: LinearModel, noise: Noise, sigma2, columns=None) -> AugmentedModel:
    """Input-bias model: Γβ = Γ (or chosen columns of it), Qβ = σ² I, Cη = 0 (§3.5.2).

    Parameters
    ----------
    model : LinearModel
        The plant model.
    noise : Noise
        The plant's covariances.
    sigma2 : float or (s,) array_like
        Variance of the bias increments.
    columns : sequence of int, optional
        The inputs that carry a bias (default: all).

    Returns
    -------
    AugmentedModel
        The input-bias model.
    """
    model = validate_model(model)
    Gamma_beta = _select_columns("Gamma", model.Gamma, columns, model.r)
    return _state_bias(model, noise, sigma2, Gamma_beta)


def disturbance_bias(model: LinearModel, noise: Noise, sigma2, columns=None) -> AugmentedModel:
    """Disturbance-bias model: Γβ = Γd (or chosen columns of it), Qβ = σ² I (§3.5.2).

    Parameters
    ----------
    model : LinearModel
        The plant model, with ``Gamma_d``.
    noise : Noise
        The plant's covariances.
    sigma2 : float or (s,) array_like
        Variance of the bias increments.
    columns : sequence of int, optional
        The disturbance channels that carry a bias (default: all).

    Returns
    -------
    AugmentedModel
        The disturbance-bias model.
    """
    model = validate_model(model)
    if model.Gamma_d is None:
        raise ValueError("model.Gamma_d is required for the disturbance-bias model")
    Gamma_beta = _select_columns("Gamma_d", model.Gamma_d, columns, model.r)
    return _state_bias(model, noise, sigma2, Gamma_beta)


def _state_bias(model, noise, sigma2, Gamma_beta):
    dtype, r, s = model.Phi.dtype, model.r, Gamma_beta.shape[1]
    return augment(model, noise, Gamma_beta, jnp.zeros((r, 0), dtype),
                   _variance_matrix("sigma2", sigma2, s, dtype), jnp.zeros((0, 0), dtype))
