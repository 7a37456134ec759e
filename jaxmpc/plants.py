"""Reference plants for studies, examples and tests.

The quadruple tank (Johansson 2000) with its limits, a family of perturbed tanks and its
nonlinear model, the CSTR of Example 1, and a seeded random-plant generator.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from .model import LinearModel, Noise, c2d

__all__ = ["cstr", "CSTR_STEADY_STATES", "NonlinearPlant", "NonlinearPlants", "PlantCase", "quadruple_tank",
           "quadruple_tank_case", "quadruple_tank_family", "quadruple_tank_nonlinear",
           "quadruple_tank_nonlinear_family", "random_plant"]

# Johansson (2000), "The quadruple-tank process", IEEE Trans. Control Syst. Technol. 8(3).
_TANK_AREA = np.array([28.0, 32.0, 28.0, 32.0])  # cm^2
_OUTLET_AREA = np.array([0.071, 0.057, 0.071, 0.057])  # cm^2
_KC = 0.50  # V/cm, level sensor gain
_G = 981.0  # cm/s^2
_SETTINGS = {
    # levels h0 (cm), pump gains k (cm^3/Vs), valve splits gamma
    "minimum_phase": dict(h0=[12.4, 12.7, 1.8, 1.4], k=[3.33, 3.35], gamma=[0.70, 0.60]),
    "non_minimum_phase": dict(h0=[12.6, 13.0, 4.8, 4.9], k=[3.14, 3.29], gamma=[0.43, 0.34]),
}


def quadruple_tank(setting: str = "minimum_phase", dt: float = 5.0) -> LinearModel:
    """Linearised quadruple-tank process (Johansson 2000), discretised by zero-order hold.

    States: the four level deviations (cm); inputs: the two pump voltages (V);
    outputs: the two lower-tank level sensors (V). ``setting`` is ``"minimum_phase"``
    (γ1 + γ2 > 1) or ``"non_minimum_phase"`` (γ1 + γ2 < 1).
    """
    if setting not in _SETTINGS:
        raise ValueError(f"setting must be one of {sorted(_SETTINGS)}, got {setting!r}")
    p = _SETTINGS[setting]
    return _tank(np.asarray(p["h0"]), p["k"], p["gamma"], _OUTLET_AREA, dt)


def _tank(h0, k, gamma, outlet, dt) -> LinearModel:
    """Return the tank discretised (:func:`_host_zoh`)."""
    family = _host_zoh(*(M[None] for M in _tank_continuous(h0, k, gamma, outlet)), dt)
    return LinearModel(*(M[0] for M in family[:3]))


def _host_zoh(A, B, C, dt) -> LinearModel:
    """Stacked plants discretised by zero-order hold on the host.

    The exponential of [[A, B], [0, 0]]·dt (:func:`~jaxmpc.c2d`'s, by scipy), as NumPy
    arrays in JAX's default float dtype, so that a fresh process compiles no program for the
    embedded plants and host-side arithmetic on them compiles nothing.
    """
    import scipy.linalg

    n, m = B.shape[-2:]
    augmented = np.zeros(A.shape[:-2] + (n + m, n + m))
    augmented[..., :n, :n], augmented[..., :n, n:] = A, B
    E = scipy.linalg.expm(augmented * dt)
    dtype = jax.dtypes.canonicalize_dtype(np.float64)
    return LinearModel(*(np.ascontiguousarray(M, dtype) for M in (E[..., :n, :n], E[..., :n, n:], C)))


def _tank_continuous(h0, k, gamma, outlet):
    """Return the linearised tank's continuous-time (A, B, C)."""
    (k1, k2), (g1, g2) = k, gamma
    T = _TANK_AREA / outlet * np.sqrt(2.0 * h0 / _G)
    a1, a2, a3, a4 = _TANK_AREA
    A = np.array([
        [-1 / T[0], 0, a3 / (a1 * T[2]), 0],
        [0, -1 / T[1], 0, a4 / (a2 * T[3])],
        [0, 0, -1 / T[2], 0],
        [0, 0, 0, -1 / T[3]],
    ])
    B = np.array([
        [g1 * k1 / a1, 0],
        [0, g2 * k2 / a2],
        [0, (1 - g2) * k2 / a3],
        [(1 - g1) * k1 / a4, 0],
    ])
    C = np.array([[_KC, 0, 0, 0], [0, _KC, 0, 0]])
    return A, B, C


class NonlinearPlant(NamedTuple):
    """A nonlinear plant for :func:`~jaxmpc.closed_loop` in deviation variables.

    ``step(x, u, d) -> x(k+1)`` and ``output(x) -> y``, with the operating point (``x_eq``,
    ``u_eq``) that the deviations are taken from.
    """

    step: Callable
    output: Callable
    x_eq: np.ndarray
    u_eq: np.ndarray


@partial(jax.tree_util.register_dataclass, data_fields=["params", "model"], meta_fields=["step", "output"])
@dataclasses.dataclass(frozen=True)
class NonlinearPlants:
    """Nonlinear plants for a study, in deviation variables.

    For :func:`~jaxmpc.run_study` and :func:`~jaxmpc.closed_loop_objective`:
    ``step(params, x, u, d) -> x(k+1)`` (d None without disturbances) and
    ``output(params, x) -> y``, traceable JAX functions of one plant's ``params``;
    ``params`` a pytree of arrays whose leading axis runs over the plants (the study's
    plant axis: e.g. parameters drawn with uncertainty); ``model`` one
    :class:`~jaxmpc.LinearModel` for the state, input and output sizes and the dtype,
    the controlled outputs z = C_r x that the metrics measure, and Γd (its columns: the
    disturbance channels; None for none). A pytree whose functions are static.
    """

    step: Callable
    output: Callable
    params: object
    model: LinearModel


def _tank_rates(theta, h, volts, inflow):
    """Return the tank levels' rates (Johansson 2000).

    The tank levels' rates (Johansson 2000) for parameters ``theta`` (pump gains k,
    valve splits gamma, outlet areas) and an inflow into the upper tanks.
    """
    (k1, k2), (g1, g2) = theta["k"], theta["gamma"]
    out = theta["outlet"] * jnp.sqrt(2 * _G * jnp.maximum(h, 0.0))
    pump = jnp.stack([g1 * k1 * volts[0], g2 * k2 * volts[1], (1 - g2) * k2 * volts[1], (1 - g1) * k1 * volts[0]])
    into = jnp.stack([out[2], out[3], inflow[0], inflow[1]])
    return (into - out + pump) / jnp.asarray(_TANK_AREA, h.dtype)


def _tank_step(theta, x, u, d=None, *, h_eq, u_eq, dt, substeps):
    """One sample of the nonlinear tank, ``substeps`` RK4 steps, in deviations from (h_eq, u_eq)."""
    h, volts = jnp.asarray(h_eq, x.dtype) + x, jnp.asarray(u_eq, x.dtype) + u
    inflow = jnp.zeros(2, x.dtype) if d is None else d
    tau = dt / substeps
    for _ in range(substeps):
        s1 = _tank_rates(theta, h, volts, inflow)
        s2 = _tank_rates(theta, h + 0.5 * tau * s1, volts, inflow)
        s3 = _tank_rates(theta, h + 0.5 * tau * s2, volts, inflow)
        s4 = _tank_rates(theta, h + tau * s3, volts, inflow)
        h = h + tau / 6 * (s1 + 2 * s2 + 2 * s3 + s4)
    return h - jnp.asarray(h_eq, x.dtype)


def _tank_output(theta, x):
    return _KC * x[:2]


def _tank_equilibrium(setting):
    """Return the nominal operating point.

    Pump voltages that hold the upper levels of ``setting``, and the lower levels they give.
    """
    p = _SETTINGS[setting]
    (k1, k2), (g1, g2) = p["k"], p["gamma"]
    a, h0 = _OUTLET_AREA, np.asarray(p["h0"])
    flow = lambda i, h: a[i] * np.sqrt(2 * _G * h)  # noqa: E731
    v = np.array([flow(3, h0[3]) / ((1 - g1) * k1), flow(2, h0[2]) / ((1 - g2) * k2)])
    level = lambda q, i: (q / a[i]) ** 2 / (2 * _G)  # noqa: E731
    h_eq = np.array([level(flow(2, h0[2]) + g1 * k1 * v[0], 0), level(flow(3, h0[3]) + g2 * k2 * v[1], 1),
                     h0[2], h0[3]])
    return h_eq, v


def _tank_parameters(setting, count, spread, rng):
    """Draw pump gains, valve splits and outlet areas as :func:`quadruple_tank_family` does.

    Pump gains, valve splits (kept in (0.05, 0.95)) and outlet areas, drawn as
    :func:`quadruple_tank_family` draws them (the same numbers for the same seed).
    """
    p = _SETTINGS[setting]
    drawn = []
    for _ in range(count):
        scale = lambda v: np.asarray(v) * (1 + spread * rng.standard_normal(np.shape(v)))  # noqa: E731
        k, gamma = scale(p["k"]), np.clip(scale(p["gamma"]), 0.05, 0.95)
        drawn.append({"k": k, "gamma": gamma, "outlet": scale(_OUTLET_AREA)})
    return drawn


def _check_tank_options(setting, substeps):
    if setting not in _SETTINGS:
        raise ValueError(f"setting must be one of {sorted(_SETTINGS)}, got {setting!r}")
    _checks.check_positive_int("substeps", substeps)


def quadruple_tank_nonlinear(setting: str = "minimum_phase", dt: float = 5.0, substeps: int = 10) -> NonlinearPlant:
    """Return the nonlinear quadruple tank (Johansson 2000), integrated by Runge–Kutta steps.

    The nonlinear quadruple tank (Johansson 2000, Torricelli outflows a√(2gh)),
    integrated over each sample ``dt`` by ``substeps`` fourth-order Runge–Kutta steps:

    A1 ḣ1 = −a1√(2gh1) + a3√(2gh3) + γ1k1v1,   A2 ḣ2 = −a2√(2gh2) + a4√(2gh4) + γ2k2v2,
    A3 ḣ3 = −a3√(2gh3) + (1−γ2)k2v2 + d1,      A4 ḣ4 = −a4√(2gh4) + (1−γ1)k1v1 + d2,

    with d an optional inflow (cm³/s) into the upper tanks. Deviations are taken from
    the equilibrium whose upper levels are those of ``setting`` (the pump voltages
    follow from them, the lower levels from the voltages), so it is the plant that
    :func:`quadruple_tank` linearises, up to the small difference in lower levels. The
    outputs are k_c·δh1, k_c·δh2; levels are clipped at 0 in the outflows.
    """
    _check_tank_options(setting, substeps)
    p = _SETTINGS[setting]
    h_eq, v = _tank_equilibrium(setting)
    theta = {"k": np.asarray(p["k"]), "gamma": np.asarray(p["gamma"]), "outlet": _OUTLET_AREA}
    step = partial(_tank_step, theta, h_eq=h_eq, u_eq=v, dt=float(dt), substeps=int(substeps))
    return NonlinearPlant(step, partial(_tank_output, theta), h_eq, v)


def quadruple_tank_nonlinear_family(count: int, spread: float = 0.05, seed: int = 0, setting: str = "minimum_phase",
                                    dt: float = 5.0, substeps: int = 10) -> NonlinearPlants:
    """Return ``count`` nonlinear quadruple tanks with drawn parameters.

    ``count`` nonlinear quadruple tanks (:func:`quadruple_tank_nonlinear`) whose pump
    gains, valve splits and outlet areas are drawn as :func:`quadruple_tank_family`
    draws them (the same values for the same seed), for a study: deviations are taken
    from the nominal operating point for every plant, so a drawn plant drifts from it at
    the nominal inputs, as a mismatched plant does. ``model`` is the nominal
    :func:`quadruple_tank` with Γd for the inflows d into the upper tanks.
    """
    count = _checks.check_positive_int("count", count)
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1), got {spread}")
    _check_tank_options(setting, substeps)
    drawn = _tank_parameters(setting, count, spread, np.random.default_rng(seed))
    params = {key: np.stack([d[key] for d in drawn]) for key in drawn[0]}
    h_eq, v = _tank_equilibrium(setting)
    step = partial(_tank_step, h_eq=h_eq, u_eq=v, dt=float(dt), substeps=int(substeps))
    p = _SETTINGS[setting]
    A, B, C = _tank_continuous(np.asarray(p["h0"]), p["k"], p["gamma"], _OUTLET_AREA)
    inflow = np.zeros((4, 2))
    inflow[2, 0], inflow[3, 1] = 1 / _TANK_AREA[2], 1 / _TANK_AREA[3]
    both = c2d(A, np.hstack([B, inflow]), C, float(dt))
    model = LinearModel(both.Phi, both.Gamma[:, :2], both.C, Gamma_d=both.Gamma[:, 2:])
    return NonlinearPlants(step, _tank_output, params, model)


class PlantCase(NamedTuple):
    """A reference plant with the limits and noise levels its studies use.

    Deviation bounds (low, high) on u, Δu and y per sample, and the plant's process and
    measurement noise covariances.
    """

    model: LinearModel
    u_bounds: tuple
    du_bounds: tuple
    y_bounds: tuple
    noise: Noise


def quadruple_tank_case(setting: str = "minimum_phase", dt: float = 5.0) -> PlantCase:
    """Return the quadruple tank with its bounds and noise: the default study's plant.

    The quadruple tank with pump swings of ±1.5 V, rates ±0.3 V per sample, sensor
    (level) deviations of ±2.5 V, level noise 0.01 cm² per sample and sensor noise
    1e-4 V².
    """
    model = quadruple_tank(setting, dt)
    two = np.ones(2)
    return PlantCase(model, (-1.5 * two, 1.5 * two), (-0.3 * two, 0.3 * two), (-2.5 * two, 2.5 * two),
                     Noise(1e-2 * np.eye(4), 1e-4 * np.eye(2)))


def quadruple_tank_family(count: int, spread: float = 0.05, seed: int = 0,
                          setting: str = "minimum_phase", dt: float = 5.0) -> LinearModel:
    """Return ``count`` quadruple tanks with drawn parameters, linearised and discretised.

    ``count`` quadruple tanks with the pump gains k, valve splits γ and outlet areas
    drawn with relative standard deviation ``spread`` around ``setting`` (γ kept in
    (0.05, 0.95)), stacked on a leading axis: the parametric uncertainty of a study.
    """
    count = _checks.check_positive_int("count", count)
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1), got {spread}")
    if setting not in _SETTINGS:
        raise ValueError(f"setting must be one of {sorted(_SETTINGS)}, got {setting!r}")
    h0 = np.asarray(_SETTINGS[setting]["h0"])
    systems = [_tank_continuous(h0, d["k"], d["gamma"], d["outlet"])
               for d in _tank_parameters(setting, count, spread, np.random.default_rng(seed))]
    return _host_zoh(*(np.stack(M) for M in zip(*systems)), float(dt))


CSTR_STEADY_STATES = ("middle", "low", "high")


def cstr(dt: float = 0.1, measured: str = "temperature", steady_state: str = "middle") -> LinearModel:
    """Return the CSTR of Example 1, linearised at a steady state and discretised.

    The CSTR of Example 1 (exothermic A → B, the Henson–Seborg parameters: V = 100 L,
    q = 100 L/min, C_Af = 1 mol/L, T_f = 350 K, k0 = 7.2e10 /min, E/R = 8750 K,
    ΔH = −5e4 J/mol, ρ C_p = 239 J/(L K), UA = 5e4 J/(min K), T_c = 300 K), linearised
    at a steady state and discretised with ``dt`` minutes. The energy balance has three
    steady states in 300–400 K: ``steady_state="middle"`` (the default) is Example 1's
    C_A ≈ 0.5 mol/L, T ≈ 350 K, a saddle (one real pole of Φ outside the unit circle);
    ``"low"`` (T ≈ 324.5 K, C_A ≈ 0.88) is the stable one and ``"high"`` (T ≈ 369.7 K,
    C_A ≈ 0.21) an unstable focus (a complex pair outside). States δC_A, δT; input the coolant temperature
    δT_c. With ``measured="temperature"`` y = δT (C = [0 1]) and the controlled output
    is δC_A (C_r = [1 0]), as in Example 1; ``measured="concentration"`` gives
    C = C_r = [1 0].
    """
    if measured not in ("temperature", "concentration"):
        raise ValueError(f"measured must be 'temperature' or 'concentration', got {measured!r}")
    if steady_state not in CSTR_STEADY_STATES:
        raise ValueError(f"steady_state must be one of {CSTR_STEADY_STATES}, got {steady_state!r}")
    V, q, CAf, Tf, k0, ER, dH, rhoCp, UA, Tc = 100.0, 100.0, 1.0, 350.0, 7.2e10, 8750.0, -5e4, 239.0, 5e4, 300.0
    # Steady states: the roots of the temperature balance, C_A from the mass balance.
    from scipy.optimize import brentq

    def balance(T):
        k = k0 * np.exp(-ER / T)
        CA = q * CAf / (q + V * k)
        return q * (Tf - T) * rhoCp + (-dH) * V * k * CA + UA * (Tc - T)

    grid = np.linspace(300.0, 400.0, 201)
    signs = np.sign(balance(grid))
    roots = [brentq(balance, a, b) for a, b, sa, sb in zip(grid, grid[1:], signs, signs[1:]) if sa != sb]
    T = dict(zip(("low", "middle", "high"), roots))[steady_state]
    k = k0 * np.exp(-ER / T)
    CA = q * CAf / (q + V * k)
    dk = k * ER / T**2
    A = np.array([[-q / V - k, -dk * CA],
                  [(-dH) * k / rhoCp, -q / V + (-dH) * dk * CA / rhoCp - UA / (V * rhoCp)]])
    B = np.array([[0.0], [UA / (V * rhoCp)]])
    conc, temp = np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])
    if measured == "temperature":
        return c2d(A, B, temp, dt, Cr=conc)
    return c2d(A, B, conc, dt)


def random_plant(seed: int, n: int, m: int, r: int, radius: float = 0.95) -> LinearModel:
    """Return a random stable discrete plant from ``seed``.

    A random stable discrete plant from ``seed``: Φ = T J T⁻¹ with J real poles and
    complex pairs drawn in the disc of ``radius``, T random; Γ and C standard normal
    (controllable and observable with probability 1).
    """
    for name, v in (("n", n), ("m", m), ("r", r)):
        _checks.check_positive_int(name, v)
    rng = np.random.default_rng(seed)
    blocks, i = [], 0
    while i < n:
        if n - i >= 2 and rng.uniform() < 0.5:
            mag, ang = radius * np.sqrt(rng.uniform()), rng.uniform(0, np.pi)
            a, b = mag * np.cos(ang), mag * np.sin(ang)
            blocks.append(np.array([[a, -b], [b, a]]))
            i += 2
        else:
            blocks.append(np.array([[rng.uniform(-radius, radius)]]))
            i += 1
    J = np.zeros((n, n))
    k = 0
    for blk in blocks:
        J[k:k + len(blk), k:k + len(blk)] = blk
        k += len(blk)
    T = rng.standard_normal((n, n)) + 2 * np.eye(n)
    Phi = T @ J @ np.linalg.inv(T)
    return LinearModel(Phi, rng.standard_normal((n, m)), rng.standard_normal((r, n)))
