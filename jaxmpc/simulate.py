"""Closed-loop simulation as one ``lax.scan`` (plant, noise, disturbances, setpoints).

The plant may differ from the controller's model in its parameters and its order
(eqs. 89–92) and may be driven by a disturbance sequence d(k) through its Γd
(eq. 93). Noise is passed as pre-drawn standard-normal sequences shaped by square
roots of the covariances, so a run is a pure function of its inputs and a PRNG key
draws them (:func:`draw_noise`).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .model import LinearModel


class Trajectory(NamedTuple):
    """Per-step x(k), y(k), u(k), r(k) and the controller's ``info`` (stacked over time)."""

    x: jax.Array
    y: jax.Array
    u: jax.Array
    r: jax.Array
    info: object


def covariance_sqrt(R):
    """A square root S with S Sᵀ = R for symmetric PSD R (eigen-decomposition, so
    singular covariances work)."""
    vals, vecs = jnp.linalg.eigh(0.5 * (R + R.T))
    return vecs * jnp.sqrt(jnp.clip(vals, 0.0, None))[None, :]


def draw_noise(key, steps: int, R1, R2):
    """Process and measurement noise sequences w (steps, n), v (steps, r) with
    covariances R1 and R2."""
    kw, kv = jax.random.split(key)
    n, r = R1.shape[0], R2.shape[0]
    w = jax.random.normal(kw, (steps, n), R1.dtype) @ covariance_sqrt(R1).T
    v = jax.random.normal(kv, (steps, r), R2.dtype) @ covariance_sqrt(R2).T
    return w, v


def closed_loop(plant: LinearModel, step: Callable, params, state, x0, setpoints, *, w=None,
                v=None, disturbances=None) -> Trajectory:
    """Run plant and controller for ``len(setpoints)`` samples:

    y(k) = C̃ x(k) + v(k);  u(k), state = step(params, state, y(k), r(k));
    x(k+1) = Φ̃ x(k) + Γ̃ u(k) + Γ̃d d(k) + w(k).

    ``w``, ``v`` and ``disturbances`` default to zero sequences. Pure and traceable:
    ``vmap`` it over plants, initial states, parameters and noise.
    """
    steps = setpoints.shape[0]
    dtype = plant.Phi.dtype
    w = jnp.zeros((steps, plant.Phi.shape[0]), dtype) if w is None else w
    v = jnp.zeros((steps, plant.C.shape[0]), dtype) if v is None else v

    def sample(carry, inputs):
        x, ctrl = carry
        r, w_k, v_k, d_k = inputs
        y = plant.C @ x + v_k
        u, ctrl, info = step(params, ctrl, y, r)
        x_next = plant.Phi @ x + plant.Gamma @ u + w_k
        if d_k is not None:
            x_next = x_next + plant.Gamma_d @ d_k
        return (x_next, ctrl), (x, y, u, info)

    _, (x, y, u, info) = lax.scan(sample, (jnp.asarray(x0, dtype), state),
                                  (setpoints, w, v, disturbances))
    return Trajectory(x, y, u, setpoints, info)
