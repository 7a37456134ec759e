"""Time to first answer: each case in a fresh Python process, XLA's default flags, no
persistent compilation cache, first and second call, peers in the same run.

    python benchmarks/bench_compile.py [--cases dare,solve_qp,...] [--repeats 1]

Cases (jaxmpc, then the peer it is measured against):

- ``import``: ``import jaxmpc`` (JAX with it), ``import jax`` alone beside it, and the
  ml_dtypes that JAX imports (0.7.0 registers its ufunc loops one by one: most of a second);
- ``dare``, ``lqr``, ``kalman_predictor``: the quadruple tank (n = 4), against scipy;
- ``solve_qp``: one closed-loop MPC QP of ``_mpc_problems`` (10 variables, 60 rows),
  against qpax and jaxopt's BoxOSQP (float32: it fails under x64) on the same QP, each
  in its own process;
- ``qp_shapes``: 40 eager ``solve_qp`` calls on QPs of random shapes (5-32 variables),
  each padded to a shared size class (``jaxmpc.qp.api.padded_size``);
- ``qp_batch_cold``: ``jax.jit`` of a vmapped ``qp_solve_working`` over 1,000 QPs (30
  variables, 200 rows) that share a set-up, started cold from ``qp_working_set``;
- ``readme_closed_loop``: the README's 100-run MPC closed loop (100 steps, ``jm.jit`` at level 0),
  from the design to the first trajectories;
- ``hard_study``: the hard-output loop of ``bench_closed_loop.py`` at 200 runs × 200
  steps from its design to its trajectories (compiled by ``jm.jit`` at level 0, as the README's), against the same
  loop written in Python around DAQP (``daqp_study``, timed from the design's matrices on); the
  design and the loop are reported apart, and the whole process's wall time beside both; with both
  cases, the ratios of the two in each round follow the table; ``daqp_script`` runs the same
  DAQP loop as a user's own script would, NumPy and DAQP alone with the design's arrays from a
  file (no JAX imported in its process), for a whole-process ratio;
- ``demo``: ``python -m jaxmpc demo`` end to end, first with an empty persistent cache
  (the command line's default), then a second time with that cache;
- ``small_study``: ``run_study`` of the hard-output MPC over 100 plants × 100 steps (at
  most ``study.QUICK_RUN_STEPS`` run-steps, so compiled at level 0), from the design on;
  ``small_study_level1`` the same compiled at level 1;
- ``tuning``: the README's tuning example, ``jm.jit(jax.value_and_grad(J))`` of
  ``closed_loop_objective`` with ``qp_method="dual"``, first call (``tuning_ipm``: with
  "auto", which is "ipm" for the traced design; ``tuning_plain``: ``jax.value_and_grad(J)``);
  ``tune``: its ``jm.tune(spec, J, [start], steps=5)``, first call, and a second from another start.

"first" is the first call's wall time (trace, compile, run), "second" a second call
on new values of the same shapes. Each process is started with XLA_FLAGS and the
compilation-cache variables removed from its environment. ``--repeats N`` runs N rounds,
each of them every case once in turn, and reports medians over the rounds.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))

PRELUDE = """
import time, json, sys
_t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
"""

CASES = {}
README_JIT = "(lambda f: jm.jit(f, level=0, split_batch=True))"  # the jit the README's closed loop is compiled with


def case(name):
    def register(code):
        CASES[name] = code
        return code
    return register


case("import")("""
import time, json
t = time.perf_counter()
import jax
alone = time.perf_counter() - t
import jaxmpc
first = time.perf_counter() - t
import ml_dtypes
print(json.dumps(dict(first=first, jax=alone, ml_dtypes=ml_dtypes.__version__)))
""")

DESIGN = PRELUDE + """
import jaxmpc as jm
from jaxmpc.plants import quadruple_tank
import scipy.linalg
m = quadruple_tank()
Phi, Gamma, C = (np.asarray(M) for M in m[:3])
args = {{"dare": (Phi, Gamma, C.T @ C, 0.1 * np.eye(2)), "lqr": (Phi, Gamma, C.T @ C, 0.1 * np.eye(2)),
        "kalman_predictor": (Phi, C, 0.01 * np.eye(4), 1e-3 * np.eye(2))}}["{fn}"]
fn = getattr(jm, "{fn}")
t = time.perf_counter(); jax.block_until_ready(fn(*args)); first = time.perf_counter() - t
args2 = tuple(1.01 * a for a in args)
t = time.perf_counter(); jax.block_until_ready(fn(*args2)); second = time.perf_counter() - t
peer_args = args if "{fn}" != "kalman_predictor" else (Phi.T, C.T, 0.01 * np.eye(4), 1e-3 * np.eye(2))
t = time.perf_counter(); scipy.linalg.solve_discrete_are(*peer_args); peer = time.perf_counter() - t
print(json.dumps(dict(first=first, second=second, peer=peer)))
"""
for _fn in ("dare", "lqr", "kalman_predictor"):
    case(_fn)(DESIGN.format(fn=_fn))

QP_FILE = os.path.join(tempfile.gettempdir(), "jaxmpc_bench_compile_qp.npz")

case("solve_qp")(PRELUDE + f"""
import jaxmpc as jm
d = np.load({QP_FILE!r})
t = time.perf_counter(); jax.block_until_ready(jm.solve_qp(d["H"], d["f"], d["A"], d["lower"], d["upper"]).x)
first = time.perf_counter() - t
t = time.perf_counter(); jax.block_until_ready(jm.solve_qp(d["H"], d["f2"], d["A"], d["lower2"], d["upper2"]).x)
print(json.dumps(dict(first=first, second=time.perf_counter() - t)))
""")

# 40 QPs of random shapes (n 5-32 variables, n-3n rows), one eager solve_qp each, as a
# benchmark set or a test suite makes them: "first" is all 40, "second" the same shapes again.
case("qp_shapes")(PRELUDE + """
import jaxmpc as jm
rng = np.random.default_rng(0)
shapes = [(n, int(rng.integers(n, 3 * n))) for n in rng.integers(5, 33, 40)]
def problem(n, m):
    M = rng.normal(size=(n, n))
    A = rng.normal(size=(m, n))
    return M @ M.T + 0.1 * np.eye(n), rng.normal(size=n), A, -rng.uniform(0.1, 1, m), rng.uniform(0.1, 1, m)
def sweep():
    t = time.perf_counter()
    for n, m in shapes:
        jax.block_until_ready(jm.solve_qp(*problem(n, m)).x)
    return time.perf_counter() - t
first = sweep()
print(json.dumps(dict(first=first, second=sweep())))
""")

# A batch of cold solves (1,000 QPs of 30 variables and 200 rows sharing one set-up) started
# from the empty working set, as qp_solve_working's docstring starts a sequence, under jax.jit.
case("qp_batch_cold")(PRELUDE + """
from jaxmpc import qp
rng = np.random.default_rng(0)
M = rng.normal(size=(30, 30))
setup = qp.qp_setup(M @ M.T + 30 * np.eye(30), rng.normal(size=(200, 30)))
lower, upper = -np.ones((1000, 200)), np.ones((1000, 200))
cold = qp.qp_working_set(setup)
solve = jax.jit(jax.vmap(lambda f, l, u: qp.qp_solve_working(setup, f, l, u, cold)[0].x))
t = time.perf_counter(); jax.block_until_ready(solve(3 * rng.normal(size=(1000, 30)), lower, upper))
first = time.perf_counter() - t
t = time.perf_counter(); jax.block_until_ready(solve(3 * rng.normal(size=(1000, 30)), lower, upper))
print(json.dumps(dict(first=first, second=time.perf_counter() - t)))
""")

case("qpax")(PRELUDE + f"""
import qpax
d = np.load({QP_FILE!r})
# qpax's form: min ½xᵀQx + qᵀx s.t. Ax = b, Gx ≤ h (no equality rows here).
def solve(f, lower, upper):
    G = np.vstack([d["A"], -d["A"]]); h = np.concatenate([upper, -lower])
    return qpax.solve_qp(d["H"], f, np.zeros((0, f.size)), np.zeros(0), G, h)[0]
t = time.perf_counter(); jax.block_until_ready(solve(d["f"], d["lower"], d["upper"])); first = time.perf_counter() - t
t = time.perf_counter(); jax.block_until_ready(solve(d["f2"], d["lower2"], d["upper2"]))
print(json.dumps(dict(first=first, second=time.perf_counter() - t)))
""")

# In float32: jaxopt 0.8.5's BoxOSQP mixes float32 and float64 branches under x64.
case("boxosqp")(PRELUDE.replace('jax.config.update("jax_enable_x64", True)', "") + f"""
from jaxopt import BoxOSQP
d = np.load({QP_FILE!r})
solver = BoxOSQP(tol=1e-6, jit=True)
def solve(f, lower, upper):
    return solver.run(params_obj=(d["H"], f), params_eq=d["A"], params_ineq=(lower, upper)).params.primal[0]
t = time.perf_counter(); jax.block_until_ready(solve(d["f"], d["lower"], d["upper"])); first = time.perf_counter() - t
t = time.perf_counter(); jax.block_until_ready(solve(d["f2"], d["lower2"], d["upper2"]))
print(json.dumps(dict(first=first, second=time.perf_counter() - t)))
""")

case("readme_closed_loop")(PRELUDE + """
import jax.numpy as jnp
import jaxmpc as jm
from jaxmpc.plants import quadruple_tank
t = time.perf_counter()
plant = quadruple_tank()
mpc = jm.mpc_design(plant, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), p=20, q=5,
                    w_e=np.eye(2), w_du=0.1 * np.eye(2), w_inf=np.eye(2), alpha=0.9,
                    u_bounds=(-1.5 * np.ones(2), 1.5 * np.ones(2)),
                    du_bounds=(-0.3 * np.ones(2), 0.3 * np.ones(2)),
                    y_bounds=(-2.5 * np.ones(2), 2.5 * np.ones(2)))
setpoints = np.tile([1.0, -0.5], (100, 1))
def run(key):
    w, v = jm.draw_noise(key, 100, 1e-4 * jnp.eye(4), 1e-4 * jnp.eye(2))
    return jm.closed_loop(plant, jm.mpc_step, mpc, jm.mpc_init(mpc), jnp.zeros(4), setpoints, w=w, v=v)
loop = JIT(jax.vmap(run))
jax.block_until_ready(loop(jax.random.split(jax.random.PRNGKey(0), 100)).y)
first = time.perf_counter() - t
t = time.perf_counter(); jax.block_until_ready(loop(jax.random.split(jax.random.PRNGKey(1), 100)).y)
print(json.dumps(dict(first=first, second=time.perf_counter() - t)))
""".replace("JIT", README_JIT))

# The hard study's scenario (setpoints and noise) and, for daqp_script, its design's
# arrays, written once by write_study: every study case reads the same inputs from it.
STUDY_FILE = os.path.join(tempfile.gettempdir(), "jaxmpc_bench_compile_study.npz")
HARD_STUDY = PRELUDE + f"""
sys.path.insert(0, {HERE!r})
import jaxmpc as jm
import bench_closed_loop as b
d = np.load({STUDY_FILE!r})
setpoints, w, v = d["setpoints"], d["w"], d["v"]
extra = dict()
{{body}}
print(json.dumps(dict(first=time.perf_counter() - t, **extra)))
"""

# jaxmpc's time includes its design (its loop alone is reported too); DAQP's loop is timed
# from the design's matrices on.
case("hard_study")(HARD_STUDY.format(
    body=("t = time.perf_counter(); params = b.design(False); jax.block_until_ready(params); "
          "design = time.perf_counter() - t; "
          f"b.jaxmpc_loop(params, setpoints, w, v, jit={README_JIT}); "
          "extra = dict(design=design, loop=time.perf_counter() - t - design)")))
case("daqp_study")(HARD_STUDY.format(
    body=('params = b.design(False); t = time.perf_counter(); '
          'b.python_loop(params, setpoints, w, v, "daqp", repeats=1)')))

# The same DAQP loop as a user's own script would run it: NumPy, DAQP and the design's
# arrays from STUDY_FILE, no JAX imported in the process.
case("daqp_script")(f"""
import time, json, sys
sys.path.insert(0, {HERE!r})
from types import SimpleNamespace
import numpy as np
import _python_loops
d = np.load({STUDY_FILE!r})
params = SimpleNamespace(**{{k: d[k] for k in ("Phi", "Gamma", "C", "L")}},
                         prediction=tuple(d[f"prediction{{i}}"] for i in range(5)), weights=(d["W_E"], d["W_U"]))
t = time.perf_counter()
_python_loops.python_loop(params, d["setpoints"], d["w"], d["v"], "daqp", repeats=1)
print(json.dumps(dict(first=time.perf_counter() - t, jax_imported="jax" in sys.modules)))
""")

SMALL_STUDY = PRELUDE + """
import jaxmpc as jm
from jaxmpc import plants, study
QUICK
case = plants.quadruple_tank_case()
mpc = jm.mpc_design(case.model, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), 20, 5, np.eye(2), 0.1 * np.eye(2),
                    np.eye(2), 0.9, case.u_bounds, case.du_bounds, case.y_bounds, soft_outputs=False)
setpoints = np.where(np.arange(100)[:, None] >= 10, np.array([2.0, 1.6]), 0.0)
family = plants.quadruple_tank_family(100, 0.05, 0)
def run(seed):
    return study.run_study({"MPC": study.mpc_controller(mpc)}, family, case.noise, setpoints,
                           seeds=np.arange(100) + seed, combine="zip", u_bounds=case.u_bounds, y_bounds=case.y_bounds)
t = time.perf_counter(); run(0); first = time.perf_counter() - t
t = time.perf_counter(); run(1)
print(json.dumps(dict(first=first, second=time.perf_counter() - t)))
"""
case("small_study")(SMALL_STUDY.replace("QUICK", ""))
case("small_study_level1")(SMALL_STUDY.replace("QUICK", "study.QUICK_RUN_STEPS = 0  # every chunk at level 1"))

TUNING = PRELUDE + """
import jax.numpy as jnp
import jaxmpc as jm
from jaxmpc import plants
from jaxmpc.tuning import Knob
case = plants.quadruple_tank_case()
setpoints = jnp.tile(jnp.array([1.0, -0.5]), (40, 1))
spec = {"w_du": Knob("positive"), "alpha": Knob("unit"), "sigma2": Knob("positive")}
design = lambda k: jm.mpc_controller(jm.mpc_design(
    case.model, jm.Noise(k["sigma2"] * jnp.eye(4), 1e-3 * jnp.eye(2)), 15, 3, jnp.eye(2),
    k["w_du"] * jnp.eye(2), jnp.eye(2), k["alpha"], case.u_bounds, case.du_bounds, case.y_bounds),
    qp_method=QP_METHOD)
t = time.perf_counter()
J = jm.closed_loop_objective(spec, design, plants.quadruple_tank_family(8, 0.05), case.noise,
                             setpoints, seeds=2, u_bounds=case.u_bounds, y_bounds=case.y_bounds)
setup = time.perf_counter() - t
theta = jm.to_theta(spec, {"w_du": 1.0, "alpha": 0.9, "sigma2": 0.01})
value_and_grad = VG
t = time.perf_counter(); value = float(jax.block_until_ready(value_and_grad(theta))[0]); first = time.perf_counter() - t
t = time.perf_counter(); jax.block_until_ready(value_and_grad(jax.tree.map(lambda t: 1.1 * t, theta)))
print(json.dumps(dict(first=first, second=time.perf_counter() - t, setup=setup, value=value)))
"""
case("tuning")(TUNING.replace("VG", "jm.jit(jax.value_and_grad(J))").replace("QP_METHOD", '"dual"'))
case("tune")(TUNING.split("theta = ")[0].replace("QP_METHOD", '"dual"') + """
start, other = {"w_du": 5.0, "alpha": 0.98, "sigma2": 1e-4}, {"w_du": 2.0, "alpha": 0.95, "sigma2": 1e-3}
t = time.perf_counter(); result = jm.tune(spec, J, [start], steps=5, progress=False); first = time.perf_counter() - t
t = time.perf_counter(); jm.tune(spec, J, [other], steps=5, progress=False); second = time.perf_counter() - t
print(json.dumps(dict(first=first, second=second, setup=setup, value=float(result.history[-1, 0]))))
""")
case("tuning_ipm")(TUNING.replace("VG", "jm.jit(jax.value_and_grad(J))").replace("QP_METHOD", '"auto"'))
case("tuning_plain")(TUNING.replace("VG", "jax.value_and_grad(J)").replace("QP_METHOD", '"dual"'))


def clean_env(**extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_FLAGS", "JAX_COMPILATION_CACHE",
                                                                     "JAX_PERSISTENT_CACHE", "JAXMPC_"))}
    env.update(extra)
    return env


def run_case(name):
    """The case's printed timings, and ``process``, the whole process's wall seconds."""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CASES[name]], capture_output=True, text=True, env=clean_env(),
                         cwd=HERE)
    wall = time.perf_counter() - t
    if out.returncode:
        raise RuntimeError(f"case {name} failed:\n{out.stderr[-3000:]}")
    return dict(json.loads(out.stdout.strip().splitlines()[-1]), process=wall)


def run_demo(cache_dir):
    """Wall seconds of ``python -m jaxmpc demo`` (its default persistent cache in ``cache_dir``)."""
    env = clean_env(JAXMPC_CACHE_DIR=cache_dir, MPLBACKEND="Agg")
    with tempfile.TemporaryDirectory() as out_dir:
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "jaxmpc", "demo", "--out", out_dir], capture_output=True,
                             text=True, env=env)
        wall = time.perf_counter() - t
    if out.returncode:
        raise RuntimeError(f"demo failed:\n{out.stderr[-3000:]}")
    return wall


def write_study():
    """The hard study's scenario, and its design's arrays for ``daqp_script``."""
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, HERE)
    import numpy as np

    import bench_closed_loop as b

    params = b.design(False)
    setpoints, w, v = b.scenario(200, 200)
    np.savez(STUDY_FILE, setpoints=setpoints, w=w, v=v, W_E=params.weights[0], W_U=params.weights[1],
             **{k: getattr(params, k) for k in ("Phi", "Gamma", "C", "L")},
             **{f"prediction{i}": params.prediction[i] for i in range(5)})


def write_qp():
    """One closed-loop QP and a second of the same shapes, for the solve_qp cases."""
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 QPs, as the cases solve them
    sys.path.insert(0, HERE)
    import numpy as np
    from _mpc_problems import closed_loop_qps

    H, A, F, lower, upper = closed_loop_qps(1, 60, seed=3)
    np.savez(QP_FILE, H=H, A=A, f=F[50], lower=lower[50], upper=upper[50], f2=F[51], lower2=lower[51],
             upper2=upper[51])


def run_round(cases, demo_dir):
    """One fresh process per case (two for the demo), in order: {case: timings or the error's last line}."""
    out = {}
    for name in cases:
        try:
            if name == "demo":
                with tempfile.TemporaryDirectory(dir=demo_dir) as cache_dir:
                    out[name] = dict(first=run_demo(cache_dir), second=run_demo(cache_dir))
            else:
                out[name] = run_case(name)
        except RuntimeError as error:
            out[name] = str(error).strip().splitlines()[-1]
    return out


def report(name, results):
    """One line of the table: medians over the rounds of ``name``'s timings."""
    import numpy as np

    failed = [r for r in results if isinstance(r, str)]
    if failed:
        return f"{name:<22}  failed: {failed[0]}"
    med = lambda key: np.median([r.get(key, np.nan) for r in results])  # noqa: E731
    notes = []
    if name == "demo":
        notes.append("python -m jaxmpc demo; second run with the first's persistent cache")
    if "jax" in results[0]:
        notes.append(f"import jax alone {med('jax'):.2f} s, ml_dtypes {results[0]['ml_dtypes']}")
    if "peer" in results[0]:
        notes.append(f"scipy {1e3 * med('peer'):.2f} ms")
    if "setup" in results[0]:
        notes.append(f"closed_loop_objective itself {med('setup'):.2f} s, J = {results[0]['value']:.10g}")
    if "loop" in results[0]:
        notes.append(f"design {med('design'):.2f} s, loop {med('loop'):.2f} s")
    if name.endswith(("study", "script")):
        notes.append(f"whole process {med('process'):.2f} s")
    if "jax_imported" in results[0]:
        notes.append("JAX imported" if results[0]["jax_imported"] else "JAX never imported")
    return f"{name:<22}{med('first'):>11.2f}{med('second'):>12.3f}  {', '.join(notes)}"


def compare_studies(rounds):
    """The hard study against DAQP's loop, round by round (each round runs both under the
    same machine load): jaxmpc's time over DAQP's, from the design on (DAQP's loop from
    the design's matrices on), for jaxmpc's loop alone, and for the whole processes."""
    import numpy as np

    def ratios(peer, keys):
        pairs = [(r["hard_study"], r[peer]) for r in rounds
                 if peer in r and not isinstance(r["hard_study"], str) and not isinstance(r[peer], str)]
        for label, key, peer_key in keys:
            if pairs:
                ratio = np.array([jaxmpc[key] / other[peer_key] for jaxmpc, other in pairs])
                print(f"  {label:<34} median {np.median(ratio):.2f}, range {ratio.min():.2f}-{ratio.max():.2f}, "
                      f"jaxmpc sooner in {int(np.sum(ratio < 1))} of {len(ratio)}")

    print(f"hard_study / DAQP's loop over {len(rounds)} rounds (below 1: jaxmpc sooner)")
    ratios("daqp_study", (("from the design on", "first", "first"), ("jaxmpc's loop alone", "loop", "first"),
                          ("whole process", "process", "process")))
    ratios("daqp_script", (("from the design on, DAQP without JAX", "first", "first"),
                           ("whole process, DAQP without JAX", "process", "process")))


def main():
    parser = argparse.ArgumentParser()
    default = ("import,dare,lqr,kalman_predictor,solve_qp,qpax,boxosqp,qp_shapes,qp_batch_cold,readme_closed_loop,"
               "hard_study,daqp_study,small_study,small_study_level1,tuning,tuning_ipm,tuning_plain,tune,demo")
    parser.add_argument("--cases", default=default)
    parser.add_argument("--repeats", type=int, default=1,
                        help="rounds, each a fresh process per case in turn (medians over the rounds)")
    args = parser.parse_args()
    cases = args.cases.split(",")
    if {"solve_qp", "qpax", "boxosqp"} & set(cases):
        write_qp()
    if {"hard_study", "daqp_study", "daqp_script"} & set(cases):
        write_study()
    # Rounds, not repeats of one case in a row: the machine's speed drifts, and a case
    # compared with its peer should have run beside it.
    with tempfile.TemporaryDirectory() as demo_dir:
        rounds = [run_round(cases, demo_dir) for _ in range(args.repeats)]
    print(f"{'case':<22}{'first (s)':>11}{'second (s)':>12}  notes")
    for name in cases:
        print(report(name, [r[name] for r in rounds]))
    if "hard_study" in cases and {"daqp_study", "daqp_script"} & set(cases):
        compare_studies(rounds)

if __name__ == "__main__":
    main()
