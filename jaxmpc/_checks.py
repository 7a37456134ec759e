"""Eager input validation (the status codes live in :mod:`jaxmpc.status`).

Two tiers: shapes and dtypes are checked on every call (they are
static, so this works on tracers too); values (finiteness, symmetry) are checked
only when the inputs are concrete, i.e. before tracing. Inside ``jit`` nothing
raises: failures are reported through the integer codes of :class:`~jaxmpc.Status`.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np


_x64_warned = False


def is_concrete(x) -> bool:
    """Whether x is a value known before tracing (not a tracer): value checks run only then."""
    return not isinstance(x, jax.core.Tracer)


def _warn_if_x64_disabled(x) -> None:
    global _x64_warned
    if _x64_warned or jax.dtypes.canonicalize_dtype(np.float64) == np.float64:
        return
    if getattr(x, "dtype", None) == np.float64:
        _x64_warned = True
        warnings.warn(
            "jaxmpc received float64 arrays but JAX's 64-bit mode is off, so the work "
            "runs in float32. Turn the 64-bit mode on at start-up for float64 (the "
            "README shows how).",
            stacklevel=4,
        )


def common_dtype(*arrays):
    """Return the floating dtype that the inputs promote to (at least float32)."""
    present = [a for a in arrays if a is not None]
    for a in present:
        _warn_if_x64_disabled(a)
    return jnp.result_type(*present, jnp.float32)


def as_array(name: str, x, dtype, ndim: int | None = None):
    """Convert ``x`` to a JAX array of ``dtype``; check its rank and, if concrete, finiteness."""
    if x is None:
        raise ValueError(f"{name} is required")
    if not isinstance(x, jax.Array | np.ndarray):
        try:
            x = np.asarray(x)
        except Exception as exc:  # pragma: no cover - exotic inputs
            raise ValueError(f"{name} could not be converted to an array: {exc}") from exc
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)
            or x.dtype == bool):
        raise ValueError(f"{name} must be real numeric, got dtype {x.dtype}")
    if ndim is not None and x.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(x.shape)}")
    if not is_concrete(x):
        return jnp.asarray(x, dtype=dtype)
    if not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"{name} has non-finite entries (NaN or inf)")
    return device_array(x, dtype)


def host_array(x, dtype=None):
    """Return ``x`` as a NumPy array where concrete, else as a JAX array.

    ``x`` as a NumPy array (of ``dtype``) where concrete, so that shaping and indexing
    it on the host compile nothing; a traced ``x`` as a JAX array.
    """
    return np.asarray(x, dtype) if is_concrete(x) else jnp.asarray(x, dtype)


def transposed(M):
    """Mᵀ; of a concrete M formed on the host (on the device a transpose compiles a program)."""
    return jax.device_put(np.asarray(M).T) if is_concrete(M) else M.T


def device_array(x, dtype):
    """Concrete ``x`` as a JAX array of ``dtype``, converted on the host and transferred.

    ``jnp.asarray`` of a NumPy array, and a dtype change on the device, compile a small
    program for each new shape, which a first call pays for every argument.
    """
    if isinstance(x, jax.Array) and x.dtype == dtype:
        return x
    return jax.device_put(np.asarray(x, dtype))


def check_shape(name: str, x, shape: tuple[int, ...]) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(x.shape)}")


def check_square(name: str, x) -> int:
    if x.ndim != 2 or x.shape[0] != x.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {tuple(x.shape)}")
    return x.shape[0]


def check_symmetric(name: str, x, rtol: float | None = None) -> None:
    """Raise if concrete ``x`` is not symmetric to a relative tolerance (dtype-based default)."""
    if not is_concrete(x):
        return
    a = np.asarray(x)
    if rtol is None:
        rtol = 1e3 * float(np.finfo(a.dtype).eps) if np.issubdtype(a.dtype, np.floating) else 0.0
    scale = max(float(np.max(np.abs(a), initial=0.0)), np.finfo(np.float64).tiny)
    asym = float(np.max(np.abs(a - a.T), initial=0.0))
    if asym > rtol * scale:
        raise ValueError(
            f"{name} must be symmetric: max |{name} - {name}^T| = {asym:.3g} exceeds "
            f"{rtol:.1g} x max |{name}| = {rtol * scale:.3g}"
        )


def check_psd(name: str, x) -> None:
    """Raise if a concrete symmetric matrix is not positive semi-definite.

    Raise if concrete symmetric ``x`` is not positive semi-definite (an eigenvalue
    below −√eps·max|x|: a negative variance or weight).
    """
    if not is_concrete(x) or np.size(x) == 0:
        return
    a = np.asarray(x, np.float64)
    lowest = float(np.linalg.eigvalsh(0.5 * (a + a.T))[0])
    eps = float(np.finfo(np.asarray(x).dtype).eps) if np.issubdtype(np.asarray(x).dtype, np.floating) else 0.0
    if lowest < -np.sqrt(eps) * float(np.max(np.abs(a))):
        raise ValueError(f"{name} must be positive semi-definite, but has the eigenvalue {lowest:.3g}")


def check_pd(name: str, x, why: str) -> None:
    """Raise if a concrete symmetric matrix is not positive definite.

    Raise if concrete symmetric ``x`` is not positive definite (its smallest eigenvalue
    not above √eps·max|x|), saying ``why`` it must be.
    """
    if not is_concrete(x):
        return
    a = np.asarray(x, np.float64)
    lowest = float(np.linalg.eigvalsh(0.5 * (a + a.T))[0]) if a.size else 0.0
    eps = float(np.finfo(np.asarray(x).dtype).eps) if np.issubdtype(np.asarray(x).dtype, np.floating) else 0.0
    if not lowest > np.sqrt(eps) * float(np.max(np.abs(a), initial=0.0)):
        raise ValueError(f"{name} must be positive definite ({why}), but has the eigenvalue {lowest:.3g}")


def weight(name: str, x, size: int, dtype):
    """Return a size×size weight or covariance: finite, symmetric and positive semi-definite."""
    x = as_array(name, x, dtype, ndim=2)
    check_shape(name, x, (size, size))
    check_symmetric(name, x)
    check_psd(name, x)
    return x


def check_filter_constant(name: str, x, size: int) -> None:
    """Check a filter constant (α of eq. 95, γ of eq. 163): a scalar or one per output, each in [0, 1]."""
    shape = tuple(np.shape(x))
    if shape not in ((), (size,)):
        raise ValueError(f"{name} must be a scalar or have {size} entries (one per output), got shape {shape}")
    if is_concrete(x):
        a = np.asarray(x, np.float64)
        if not bool(np.all((a >= 0.0) & (a <= 1.0))):
            raise ValueError(f"{name} must lie in [0, 1], got {a}")


def check_bounds(name: str, pair, size: int, scalars: bool = False) -> None:
    """Return a (low, high) pair of bound vectors of ``size`` entries (or scalars, where ``scalars``).

    Shapes always, and where concrete no NaN (±inf for none) and low ≤ high.
    """
    if not isinstance(pair, tuple | list) or len(pair) != 2:
        raise ValueError(f"{name} must be a (low, high) pair, got {pair!r}")
    for side, b in zip(("low", "high"), pair):
        shape = tuple(np.shape(b))
        if shape != (size,) and not (scalars and shape == ()):
            raise ValueError(f"{name}: {side} must have {size} entries" + (" (or be a scalar)" if scalars else "")
                             + f", got shape {shape}")
    low, high = pair
    if not (is_concrete(low) and is_concrete(high)):
        return
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if np.any(np.isnan(low)) or np.any(np.isnan(high)):
        raise ValueError(f"{name} has NaN entries (use ±inf for absent bounds)")
    if np.any(low > high):
        raise ValueError(f"{name}: low must not exceed high")


def check_positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def state_space(names: tuple[str, str, str], Phi, Gamma, C, dtype):
    """Validate a (Φ, Γ, C) triple: Φ square n×n, Γ with n rows, C with n columns."""
    nP, nG, nC = names
    Phi = as_array(nP, Phi, dtype, ndim=2)
    n = check_square(nP, Phi)
    Gamma = as_array(nG, Gamma, dtype, ndim=2)
    if Gamma.shape[0] != n:
        raise ValueError(f"{nG} must have {n} rows ({nP} is {n}x{n}), got shape {tuple(Gamma.shape)}")
    C = as_array(nC, C, dtype, ndim=2)
    if C.shape[1] != n:
        raise ValueError(f"{nC} must have {n} columns ({nP} is {n}x{n}), got shape {tuple(C.shape)}")
    return Phi, Gamma, C


def renamed_keywords(**renames: str):
    """Keep old keyword spellings working for a release, with a ``DeprecationWarning``.

    ``@renamed_keywords(W_e="w_e")`` maps a call's ``W_e=`` onto ``w_e=``; giving both is
    a ``TypeError``, as for any argument given twice.
    """
    def decorate(func):
        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            for old, new in renames.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{func.__name__}() got both {old!r} and its new name {new!r}")
                    warnings.warn(f"{func.__name__}({old}=...) is deprecated; use {new}=...", DeprecationWarning,
                                  stacklevel=2)
                    kwargs[new] = kwargs.pop(old)
            return func(*args, **kwargs)
        return wrapper
    return decorate
