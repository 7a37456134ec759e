"""XLA settings for compile-bound work: the test suite and the command line's study.

A Monte Carlo study or a test compiles one large program (the QP solver's phases in a
closed-loop scan) and runs it for seconds, so XLA's CPU compile time dominates. Two
settings halve it, with the same results: LLVM at optimisation level 0, and (jaxlib
0.10) the CPU kernel emitters that precede the MLIR fusion emitters, which put each
fusion through an MLIR pipeline of its own (about 20 ms apiece). They slow long runs
(the benchmarks keep the defaults). XLA reads XLA_FLAGS once, when JAX starts its
backend, and aborts on a flag it does not know, so the second is given for the
tested jaxlib series only. The library itself never sets them.
"""

from importlib.metadata import version


def fast_compile_flags() -> str:
    """XLA_FLAGS for compile-bound work (module docstring)."""
    flags = ["--xla_backend_optimization_level=0"]
    if version("jaxlib").startswith("0.10."):
        flags.append("--xla_cpu_use_fusion_emitters=false")
    return " ".join(flags)
