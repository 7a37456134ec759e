"""The floating-point operations a function performs on one problem: its jaxpr run
eagerly, each loop for its actual trip count, each branch only where taken.

Counted: 2·(output size)·(contracted size) for ``dot_general``, the output size for
float elementwise arithmetic, the input size for float reductions. Not counted:
comparisons, selects, gathers and other data movement. On one problem ``unless``
skips its phase where done and ``iterate`` is a plain loop, so the count is the
algorithm's own work, without the padding and masked lanes of a batched run.
"""

import math

import jax
import numpy as np
from jax.extend import core

ELEMENTWISE = {"add", "sub", "mul", "div", "max", "min", "neg", "abs", "sqrt", "rsqrt", "exp", "log", "pow",
               "integer_pow", "square", "sign", "tanh", "logistic", "log1p", "expm1"}
REDUCTIONS = {"reduce_sum", "reduce_max", "reduce_min", "cumsum", "cummax", "argmax", "argmin"}
SUBJAXPRS = ("jaxpr", "call_jaxpr", "fun_jaxpr", "call")  # pjit, custom_jvp/vjp, custom_vmap


def _floating(aval):
    return np.issubdtype(aval.dtype, np.floating)


def _eqn_flops(eqn):
    name = eqn.primitive.name
    if name == "dot_general" and _floating(eqn.invars[0].aval):
        (contracting, _), _ = eqn.params["dimension_numbers"]
        lhs = eqn.invars[0].aval
        return 2 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs.shape[d] for d in contracting)
    if name in ELEMENTWISE and _floating(eqn.outvars[0].aval):
        return math.prod(eqn.outvars[0].aval.shape)
    if name in REDUCTIONS and _floating(eqn.invars[0].aval):
        return math.prod(eqn.invars[0].aval.shape)
    return 0


class _Counter:
    def __init__(self):
        self.flops = 0

    def closed(self, closed_jaxpr, args):
        return self.run(closed_jaxpr.jaxpr, closed_jaxpr.consts, args)

    def run(self, jaxpr, consts, args):
        env = dict(zip(jaxpr.constvars, consts)) | dict(zip(jaxpr.invars, args))
        read = lambda v: v.val if isinstance(v, core.Literal) else env[v]  # noqa: E731
        for eqn in jaxpr.eqns:
            outs = self.eqn(eqn, [read(v) for v in eqn.invars])
            env.update(zip(eqn.outvars, outs if eqn.primitive.multiple_results else [outs]))
        return [read(v) for v in jaxpr.outvars]

    def eqn(self, eqn, args):
        name, p = eqn.primitive.name, eqn.params
        if name == "while":
            cond_consts, body_consts = p["cond_nconsts"], p["body_nconsts"]
            carry = args[cond_consts + body_consts:]
            while bool(self.closed(p["cond_jaxpr"], args[:cond_consts] + carry)[0]):
                carry = self.closed(p["body_jaxpr"], args[cond_consts:cond_consts + body_consts] + carry)
            return carry
        if name == "scan":
            consts, carries = p["num_consts"], p["num_carry"]
            carry, xs, ys = args[consts:consts + carries], args[consts + carries:], []
            steps = range(p["length"])
            for i in reversed(steps) if p["reverse"] else steps:
                out = self.closed(p["jaxpr"], args[:consts] + carry + [x[i] for x in xs])
                carry = out[:carries]
                ys.append(out[carries:])
            ys = ys[::-1] if p["reverse"] else ys
            return carry + [np.stack([y[j] for y in ys]) if ys else np.zeros(v.aval.shape, v.aval.dtype)
                            for j, v in enumerate(eqn.outvars[carries:])]
        if name == "cond":
            return self.closed(p["branches"][int(args[0])], args[1:])
        for key in SUBJAXPRS:
            sub = p.get(key)
            if isinstance(sub, core.ClosedJaxpr):
                return self.closed(sub, args)
            if isinstance(sub, core.Jaxpr):
                return self.run(sub, [], args)
        self.flops += _eqn_flops(eqn)
        return eqn.primitive.bind(*args, **p)


def count_flops(fn, problems):
    """Floating-point operations of ``fn(*problem)`` for each problem (tuples of arrays
    of one shape), traced once."""
    closed = jax.make_jaxpr(fn)(*problems[0])
    counts = []
    for problem in problems:
        counter = _Counter()
        counter.closed(closed, list(jax.tree_util.tree_leaves(problem)))
        counts.append(counter.flops)
    return counts
