"""Random unmeasured disturbances for studies (notes §3.5.2, eqs. 93–94).

A study's ``disturbances`` may be fixed scenarios (arrays) or a :class:`RandomDisturbance`:
disturbance statistics from which each run draws its own sequence d(k), entering the
plant through Γd, from its seed. Per channel, d(k) is the sum of

* a constant ``mean``;
* stationary first-order coloured noise (the drifting disturbance of eq. 93)
  c(k+1) = a c(k) + √(1 − a²) σ ε(k), c(0) ~ N(0, σ²), ε(k) ~ N(0, 1), so that c has
  variance σ² and lag-1 correlation a (``std`` = σ, ``pole`` = a);
* random steps: at each sample a step starts with probability ``step_rate``, of size
  N(0, ``step_std``²), and stays (a compound-Bernoulli walk: steps of random size and
  time).

The draw uses its own stream of the run's key, so adding a random disturbance leaves the
run's process and measurement noise as they were.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks

__all__ = ["draw_for_seed", "random_disturbance", "RandomDisturbance"]

DISTURBANCE_STREAM = 1  # jax.random.fold_in(PRNGKey(seed), DISTURBANCE_STREAM) draws a run's d(k)


class RandomDisturbance(NamedTuple):
    """Per-channel statistics of the disturbance d(k) (module docstring); each (n_d,).

    Attributes
    ----------
    mean, std : (n_d,) array
        Mean and standard deviation of the coloured noise.
    pole : (n_d,) array
        Its pole.
    step_rate : (n_d,) array
        Probability of a step per sample.
    step_std : (n_d,) array
        Standard deviation of a step.
    """

    mean: jax.Array
    std: jax.Array
    pole: jax.Array
    step_rate: jax.Array
    step_std: jax.Array

    @property
    def channels(self) -> int:
        """The number of disturbance channels n_d."""
        return self.mean.shape[-1]


def random_disturbance(channels: int, *, mean=0.0, std=0.0, pole=0.0, step_rate=0.0, step_std=0.0,
                       dtype=None) -> RandomDisturbance:
    """:class:`RandomDisturbance` for ``channels`` disturbance inputs (the columns of the plants' Γd).

    Each statistic a scalar or one per channel: ``std`` ≥ 0 and ``pole`` in [0, 1) for the
    coloured noise, ``step_rate`` in [0, 1] the probability of a step per sample,
    ``step_std`` ≥ 0 its size.

    Parameters
    ----------
    channels : int
        Number of disturbance inputs n_d.
    mean, std, pole, step_rate, step_std : float or (n_d,) array_like
        The statistics.
    dtype : dtype, optional
        Their dtype.

    Returns
    -------
    RandomDisturbance
        The statistics, each (n_d,).
    """
    channels = _checks.check_positive_int("channels", channels)
    values = {}
    for name, value, low, high in (("mean", mean, -np.inf, np.inf), ("std", std, 0.0, np.inf),
                                   ("pole", pole, 0.0, 1.0 - 1e-12), ("step_rate", step_rate, 0.0, 1.0),
                                   ("step_std", step_std, 0.0, np.inf)):
        a = np.asarray(value, np.float64)
        if a.shape not in ((), (channels,)):
            raise ValueError(f"{name} must be a scalar or have {channels} entries (one per channel), "
                             f"got shape {a.shape}")
        if not np.all(np.isfinite(a)) or np.any(a < low) or np.any(a > high):
            raise ValueError(f"{name} must lie in [{low:g}, {high:g}], got {value!r}")
        values[name] = jnp.asarray(np.broadcast_to(a, (channels,)), dtype)
    return RandomDisturbance(**values)


def draw(disturbance: RandomDisturbance, key, steps: int):
    """One sequence d(0…steps−1), shape (steps, n_d), from ``key``."""
    dtype = disturbance.mean.dtype
    k0, k_noise, k_when, k_size = jax.random.split(key, 4)
    a, sigma = disturbance.pole, disturbance.std
    c0 = sigma * jax.random.normal(k0, sigma.shape, dtype)
    eps = jax.random.normal(k_noise, (steps - 1,) + sigma.shape, dtype)

    def ar1(c, e):
        c = a * c + jnp.sqrt(1.0 - a * a) * sigma * e
        return c, c

    coloured = jnp.concatenate([c0[None], jax.lax.scan(ar1, c0, eps)[1]])
    starts = jax.random.uniform(k_when, (steps,) + sigma.shape, dtype) < disturbance.step_rate
    sizes = disturbance.step_std * jax.random.normal(k_size, (steps,) + sigma.shape, dtype)
    return disturbance.mean + coloured + jnp.cumsum(jnp.where(starts, sizes, 0.0), axis=0)


def draw_for_seed(disturbance: RandomDisturbance, seed, steps: int):
    """Return the sequence a study's run with noise seed ``seed`` receives."""
    return draw(disturbance, jax.random.fold_in(jax.random.PRNGKey(seed), DISTURBANCE_STREAM), steps)
