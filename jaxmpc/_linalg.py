"""Small dense linear-algebra kernels shared by the design code (one problem, no batch axis).

Their forms are chosen for ``vmap`` over many members on CPU (products as sums of outer
products, solves by a Gauss–Jordan loop). A program traced for one problem alone
(:func:`one_problem`; jaxmpc's design entry points called eagerly) writes each product
as one ``dot``, each solve by LAPACK's QR and each SPD inverse by its Cholesky factor
instead: the same results to rounding, in fewer operations to trace, lower and compile.
The module also holds the row gather and scatter (:func:`rows`, :func:`put_rows`) of
the solvers' batched state, and the first rows of a row mask (:func:`first_true`).
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.flatten_util import ravel_pytree

HIGHEST = lax.Precision.HIGHEST


_UNROLL_MAX = 16
_ONE_PROBLEM = contextvars.ContextVar("jaxmpc_one_problem", default=False)


@contextlib.contextmanager
def one_problem():
    """Trace what runs inside for one problem.

    :func:`mm` as one ``dot``, :func:`solve` by LAPACK's QR, :func:`spd_inverse` by its
    Cholesky factor. Only for programs that are not ``vmap``-ed over many members (there the
    batched forms are faster, and LAPACK calls nested in loops under ``vmap`` can deadlock:
    :func:`spd_inverse`).
    """
    token = _ONE_PROBLEM.set(True)
    try:
        yield
    finally:
        _ONE_PROBLEM.reset(token)


def tracing_one_problem() -> bool:
    """Whether the trace under way is inside :func:`one_problem`."""
    return _ONE_PROBLEM.get()


def materialize(x):
    """x, computed once.

    XLA's CPU fusion inlines elementwise producers into each consumer and recomputes them
    per element, so a product of small matrices written elementwise (:func:`mm`) and nested
    in another costs n times its flops. Writing a row of x back into x, an in-place
    dynamic-update-slice, ends the fusion at no cost (a reduction would do it with one).
    """
    return x.at[0].set(x[0])


def mv(M, v):
    """M v at full precision (no TF32 on GPUs), written v Mᵀ.

    Under ``vmap`` over v XLA then forms a batch × rows product, where M @ v gives rows ×
    batch and transposes it back to the batch-major layout of the other operands. With M
    batched too it is a batched ``dot``, faster on CPU for the QP's per-member mat-vecs than
    an elementwise product and row sums. (Products of two matrices are another matter:
    :func:`mm`.) One ``dot_general`` contracting v's last axis with M's columns, which
    traces no transpose of M.
    """
    dtype = jnp.result_type(M, v)
    return lax.dot_general(jnp.asarray(v, dtype), jnp.asarray(M, dtype), (((jnp.ndim(v) - 1,), (1,)), ((), ())),
                           precision=HIGHEST)


def affine(fn, *args):
    """``fn(*args)`` for ``fn`` affine in its array arguments, as one product.

    fn(0) + J a, with a the arguments stacked and J = ∂fn/∂a (exact, fn being affine). fn(0)
    and J depend only on what ``fn`` closes over, so under ``vmap`` over the arguments they
    are formed once, and a batch of evaluations is one batch × |a| by |a| × |fn| product
    (:func:`mv`) in place of fn's own chain of products.
    """
    a, unravel_args = ravel_pytree(args)
    zero = jnp.zeros(a.shape, a.dtype)
    flat = lambda v: ravel_pytree(fn(*unravel_args(v)))[0]  # noqa: E731
    offset, unravel_out = ravel_pytree(fn(*unravel_args(zero)))
    return unravel_out(offset + mv(jax.jacfwd(flat)(zero), a))


def mm(a, b):
    """Matrix product at full precision (no TF32 on GPUs).

    For small inner dimensions it is written as a sum of outer products, which XLA
    fuses into one elementwise loop; under ``vmap`` on CPU that beats a batch of tiny
    ``dot`` calls. The product is materialised (:func:`materialize`): the DARE's
    doubling nests products, which XLA would otherwise recompute inside their
    consumers. Traced for one problem (:func:`one_problem`) it is one ``dot``.
    """
    if a.ndim == 2 and b.ndim == 2 and a.shape[1] <= _UNROLL_MAX and not _ONE_PROBLEM.get():
        acc = a[:, 0, None] * b[None, 0, :]
        for j in range(1, a.shape[1]):
            acc = acc + a[:, j, None] * b[None, j, :]
        return materialize(acc)
    return jnp.matmul(a, b, precision=HIGHEST)


SOLVE_ELIMINATE_MAX = 10  # solve() eliminates in array form up to this size, calls LAPACK above


def solve(M, rhs):
    """M⁻¹ rhs for a general square M (rhs a matrix).

    Up to ``SOLVE_ELIMINATE_MAX`` by Gauss–Jordan elimination with partial pivoting in
    array form: a loop over the pivots (one loop body in the program, whatever n), the
    pivot row swapped in by a one-hot update. Under ``vmap`` on CPU that beats LAPACK's
    batched LU with 2n right-hand sides; larger systems go to ``jnp.linalg.solve``. A
    program traced for one problem (:func:`one_problem`) solves R x = Qᵀ rhs with
    LAPACK's QR of M: its two calls and a triangular solve hold no loop, where LU's
    pivots become a permutation by a loop in the program, so it lowers and compiles in
    less. A singular M gives non-finite entries either way.
    """
    n = M.shape[0]
    if _ONE_PROBLEM.get():
        q, r = lax.linalg.qr(M, full_matrices=False)
        return lax.linalg.triangular_solve(r, q.T @ rhs, left_side=True, lower=False)
    if n > SOLVE_ELIMINATE_MAX:
        return jnp.linalg.solve(M, rhs)
    rows = jnp.arange(n)

    def pivot_step(k, aug):
        column = lax.dynamic_index_in_dim(aug, k, axis=1, keepdims=False)
        pivot = jnp.argmax(jnp.where(rows >= k, jnp.abs(column), -1.0))
        to_k = (rows == k).astype(M.dtype) - (rows == pivot).astype(M.dtype)
        aug = aug - to_k[:, None] * (aug[k] - aug[pivot])[None, :]  # swap rows k and pivot
        row = aug[k] / lax.dynamic_index_in_dim(aug[k], k, keepdims=False)
        factor = jnp.where(rows == k, 0.0, lax.dynamic_index_in_dim(aug, k, axis=1, keepdims=False))
        return jnp.where((rows == k)[:, None], row[None, :], aug - factor[:, None] * row[None, :])

    return lax.fori_loop(0, n, pivot_step, jnp.concatenate([M, rhs], axis=1))[:, n:]


def symmetrize(x):
    return 0.5 * (x + x.T)


def eps(dtype) -> float:
    return float(jnp.finfo(dtype).eps)


def default_tol(dtype, float64: float, float32: float) -> float:
    return float64 if jnp.dtype(dtype) == jnp.float64 else float32


def fro(x):
    return jnp.sqrt(jnp.sum(x * x))


def rows(a, index):
    """``a[index]`` on the first axis, for indices (of any shape) known to be in range: one gather, which clamps.

    Plain indexing also wraps negative indices, and under ``vmap`` the operations for that,
    which are traced, lowered and compiled, outnumber the gather.
    """
    index = jnp.asarray(index)
    numbers = lax.GatherDimensionNumbers(offset_dims=tuple(range(index.ndim, index.ndim + a.ndim - 1)),
                                         collapsed_slice_dims=(0,), start_index_map=(0,))
    return lax.gather(a, index[..., None], numbers, (1,) + a.shape[1:], mode=lax.GatherScatterMode.CLIP)


def put_rows(a, index, values, add=False):
    """Set rows of ``a`` at non-negative indices by one scatter, dropping those past the end.

    ``a.at[index].set(values, mode="drop")`` on the first axis (``.add`` with
    ``add``), for non-negative indices (of any shape; rows past the end are dropped):
    one scatter, without the negative-index wrap of ``.at``.
    """
    index = jnp.asarray(index)
    values = jnp.broadcast_to(jnp.asarray(values, a.dtype), index.shape + a.shape[1:])
    numbers = lax.ScatterDimensionNumbers(update_window_dims=tuple(range(index.ndim, index.ndim + a.ndim - 1)),
                                          inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,))
    return (lax.scatter_add if add else lax.scatter)(a, index[..., None], values, numbers,
                                                     mode=lax.GatherScatterMode.FILL_OR_DROP)


def first_true(mask, size: int):
    """Return the indices of the first ``size`` true entries of a 1-D ``mask``, in order, 0 past the last.

    ``jnp.nonzero(mask, size=size, fill_value=0)[0]`` as int32, in elementwise operations
    and small sums, which XLA fuses: the mask as 32-bit words, and for slot j and word k
    the (j − c_k)-th set bit of word k (c_k the set bits of the words before k), found by a
    binary search on bit counts. ``nonzero`` takes two cumulative sums and a scatter,
    which under ``vmap`` on CPU cost more for a few slots out of a mask of rows (a
    working set; benchmarks/RESULTS.md). The work is ``size`` × the words, so where that
    exceeds twice the mask's length (about 64 slots and more) ``nonzero`` is taken instead.
    """
    m = mask.shape[0]
    words = -(-m // 32)
    if size * words > 2 * m:
        return jnp.nonzero(mask, size=size, fill_value=0)[0].astype(jnp.int32)
    bits = jnp.pad(mask, (0, 32 * words - m)).reshape(words, 32)
    word = jnp.sum(jnp.where(bits, np.left_shift(np.uint32(1), np.arange(32, dtype=np.uint32)), np.uint32(0)),
                   axis=1, dtype=jnp.uint32)
    count = lax.population_count(word).astype(jnp.int32)
    before = jnp.sum(jnp.where(np.tri(words, k=-1, dtype=bool), count, 0), axis=1)  # c_k
    rank = np.arange(size, dtype=np.int32)[:, None] - before[None, :]  # (slot, word)
    held = (rank >= 0) & (rank < count[None, :])
    word = jnp.broadcast_to(word, rank.shape)
    position = jnp.zeros(rank.shape, jnp.uint32)
    for width in (16, 8, 4, 2, 1):  # does the wanted bit lie past the next ``width`` bits from ``position``?
        low = lax.population_count(jnp.right_shift(word, position) & np.uint32(2**width - 1)).astype(jnp.int32)
        past = rank >= low
        position = position + jnp.where(past, np.uint32(width), np.uint32(0))
        rank = rank - jnp.where(past, low, 0)
    index = 32 * np.arange(words, dtype=np.int32)[None, :] + position.astype(jnp.int32)
    return jnp.sum(jnp.where(held, index, 0), axis=1, dtype=jnp.int32)


def inf_norm(v):
    """Max |v_i|, 0 for an empty v."""
    return jnp.max(jnp.abs(v), initial=0.0)


def spectral_radius(M, squarings: int = 24):
    """Spectral radius ρ(M) from ‖M^(2^j)‖^(1/2^j), by repeated squaring with rescaling.

    Works on every backend (no non-symmetric eigensolver) and under ``vmap``. The
    estimate never falls below ρ(M) (up to rounding) and exceeds it by a factor
    c^(2^-squarings), c the conditioning of M's eigenvectors (Jordan blocks included):
    with 24 squarings about 1e-6 relative for c = 1e7, so ρ(M) = 1 is never taken for
    stable, while only loops whose radius lies within about 1e-6 of 1 can be taken for
    unstable.
    """
    dtype = M.dtype
    tiny = jnp.finfo(dtype).tiny

    def body(_, carry):
        P, log_scale = carry
        P2 = mm(P, P)
        s = jnp.maximum(fro(P2), tiny)
        return P2 / s, 2.0 * log_scale + jnp.log(s)

    s0 = jnp.maximum(fro(M), tiny)
    _, log_scale = lax.fori_loop(0, squarings, body, (M / s0, jnp.log(s0)))
    return jnp.exp(log_scale / 2.0**squarings)


# [13/13] Padé coefficients b_0 … b_13 and the 1-norm θ13 up to which the approximant is
# exact to double precision (Higham, 2005, Table 2.3 and eq. 2.3).
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0, 129060195264000.0,
           10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152
EXPM_MAX_SQUARINGS = 16  # as jax.scipy.linalg.expm: a larger 1-norm than θ13 · 2^16 gives NaN


def expm(M):
    """Compute exp(M) by scaling and squaring with the [13/13] Padé approximant.

    exp(M) by scaling and squaring with the [13/13] Padé approximant (Higham, 2005,
    Algorithm 2.3 at its largest degree): A = M / 2^s with ‖A‖₁ ≤ θ13, exp(A) ≈ (V − U)⁻¹(V + U),
    then s squarings. The lower degrees that scipy and JAX take for small norms only save
    products; one branch for every norm is a much shorter program to trace and compile.
    The squarings are a loop of fixed length (so reverse-mode differentiation works);
    NaN where s would exceed ``EXPM_MAX_SQUARINGS``.
    """
    b = _PADE13
    norm = jnp.max(jnp.sum(jnp.abs(M), axis=0))
    s = jnp.maximum(jnp.ceil(jnp.log2(jnp.maximum(norm, jnp.finfo(M.dtype).tiny) / _THETA13)), 0.0)
    A = M / 2.0 ** s
    eye = jnp.eye(M.shape[0], dtype=M.dtype)
    A2 = mm(A, A)
    A4 = mm(A2, A2)
    A6 = mm(A4, A2)
    U = mm(A, mm(A6, b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye)
    V = mm(A6, b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * eye
    R = solve(V - U, V + U)
    R = lax.fori_loop(0, EXPM_MAX_SQUARINGS, lambda k, R: jnp.where(k < s, mm(R, R), R), R)
    return jnp.where(s <= EXPM_MAX_SQUARINGS, R, jnp.nan)


def stein_doubling(A, Q, max_iter: int = 60):
    """Solve X = A X Aᵀ + Q (Q symmetric) for stable A by Smith's doubling.

    X = Σ_k A^k Q (Aᵀ)^k; step j adds the next 2^j terms, so it converges
    quadratically in ρ(A). Returns (X, converged); ``converged`` is False when A is not
    stable (the sum does not settle) and X is then not meaningful.
    """
    tol = 10.0 * eps(Q.dtype)

    def cond(carry):
        j, _, _, done = carry
        return (j < max_iter) & ~done

    def body(carry):
        j, X, Ak, _ = carry
        X_new = X + mm(mm(Ak, X), Ak.T)
        Ak_new = mm(Ak, Ak)
        step = fro(X_new - X)
        done = (step <= tol * fro(X_new)) | ~jnp.all(jnp.isfinite(X_new))
        return j + 1, X_new, Ak_new, done

    init = (jnp.int32(0), Q, A, jnp.array(False))
    _, X, _, _ = lax.while_loop(cond, body, init)
    converged = jnp.all(jnp.isfinite(X)) & (spectral_radius(A) < 1.0)
    return symmetrize(X), converged


SPLIT_ABOVE = 32  # spd_inverse eliminates in one loop up to this size, splits in halves above


def spd_inverse(K):
    """Inverse of a symmetric positive-definite K by Gauss–Jordan without pivoting.

    Pivots of an SPD matrix stay positive, so no pivoting is needed. Written in plain
    array operations, with no LAPACK custom call, so it can run inside loops under
    ``vmap``: with jaxlib 0.10 on CPU, batched LAPACK calls (``cho_factor``,
    ``linalg.inv``) nested in ``while_loop``/``fori_loop`` under ``vmap`` were seen to
    deadlock in the FFI's parallel batch map for batches of about 800 and more. Up to
    ``SPLIT_ABOVE`` the elimination is one loop over the pivots (one loop body in the
    program, whatever n, where an unrolled elimination compiled n copies); a larger K is
    split in halves [[A, B], [Bᵀ, D]] and inverted through the Schur complement
    S = D − Bᵀ A⁻¹ B (SPD too), so most of the work is matrix products. A program traced
    for one problem (:func:`one_problem`) takes LAPACK's Cholesky factor L and
    L⁻ᵀ L⁻¹ (no loop in the program; a K that is not positive definite gives NaN).
    """
    n = K.shape[0]
    if _ONE_PROBLEM.get():
        L_inv = lax.linalg.triangular_solve(lax.linalg.cholesky(K), jnp.eye(n, dtype=K.dtype), left_side=True,
                                            lower=True)
        return symmetrize(jnp.matmul(L_inv.T, L_inv, precision=HIGHEST))
    if n > SPLIT_ABOVE:
        h = n // 2
        A_inv = spd_inverse(K[:h, :h])
        AB = A_inv @ K[:h, h:]
        S_inv = spd_inverse(K[h:, h:] - K[:h, h:].T @ AB)
        upper_right = -AB @ S_inv
        return symmetrize(jnp.block([[A_inv - upper_right @ AB.T, upper_right], [upper_right.T, S_inv]]))
    index = jnp.arange(n)

    def pivot_step(k, M):
        at_k = index == k
        column = lax.dynamic_index_in_dim(M, k, axis=1, keepdims=False)
        inverse_pivot = 1.0 / column[k]
        row = jnp.where(at_k, inverse_pivot, M[k] * inverse_pivot)
        M = jnp.where(at_k[None, :], 0.0, M) - jnp.outer(jnp.where(at_k, 0.0, column), row)
        return jnp.where(at_k[:, None], row[None, :], M)

    return symmetrize(lax.fori_loop(0, n, pivot_step, K))


def jacobi_spd_inverse(K):
    """K⁻¹ for a symmetric positive-definite K as D (D K D)⁻¹ D, D = diag(K)^(−½).

    The Jacobi scaling puts ones on the diagonal that :func:`spd_inverse` eliminates.
    """
    d = 1.0 / jnp.sqrt(jnp.diagonal(K))
    return d[:, None] * spd_inverse(d[:, None] * K * d[None, :]) * d[None, :]


def masked(ok, x):
    """``x`` where ``ok`` else zeros: keeps NaN/inf of failed members out of results."""
    return jax.tree_util.tree_map(lambda a: jnp.where(ok, a, jnp.zeros_like(a)), x)
