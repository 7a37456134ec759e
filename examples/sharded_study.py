"""A study sharded over several devices gives the numbers of the unsharded run.

    python examples/sharded_study.py

On one CPU this forces four host devices (the flag must be set before JAX starts); on
a machine with several GPUs leave the flag out and ``jax.devices()`` lists them. For
several hosts, call ``jax.distributed.initialize()`` at the start of every process:
``jax.devices()`` then spans all hosts and ``run_study`` shards each chunk over them.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")

import time  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants  # noqa: E402

case = plants.quadruple_tank_case()
C = np.asarray(case.model.C)
lqg = jm.lqg_design(case.model, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), C.T @ C, 0.1 * np.eye(2), 0.9)
args = ({"LQG": jm.lqg_controller(lqg)}, plants.quadruple_tank_family(2000, 0.05), case.noise,
        np.ones((100, 2)))
for devices in (jax.devices()[:1], jax.devices()):
    t0 = time.perf_counter()
    res = jm.run_study(*args, seeds=2000, combine="zip", devices=devices)
    print(f"{len(devices)} device(s): mean cost {res.metrics['LQG'].cost.mean():.12f} "
          f"({time.perf_counter() - t0:.1f} s with compilation)")
