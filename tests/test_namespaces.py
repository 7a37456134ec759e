"""The public surface: every flat name of ``jaxmpc`` is also its module's, and the QP
package's ``__all__`` names what it has."""

import jaxmpc as jm

MODULES = [jm.actuators, jm.estimators, jm.lqg, jm.mpc, jm.move_plan, jm.mpc_unconstrained, jm.model, jm.riccati,
           jm.kalman, jm.observers, jm.prediction, jm.targets, jm.qp, jm.controllers, jm.design_review, jm.results,
           jm.terminal, jm.disturbances, jm.state_space_mpc, jm.simulate, jm.study, jm.summary, jm.sweep, jm.tuning,
           jm.plants, jm.plots, jm.status]
# Helpers whose modules are internal (_compile, _linalg, _internals): reached through the flat names only.
FLAT_ONLY = {"jit", "compilation_cache", "spectral_radius", "FastPathWarning"}


def test_every_flat_name_is_also_a_module_name():
    for name in jm.__all__:
        if name in FLAT_ONLY:
            continue
        value = getattr(jm, name)
        assert any(getattr(module, name, None) is value for module in MODULES), name


def test_qp_package_exports():
    assert all(hasattr(jm.qp, name) for name in jm.qp.__all__)
    # definite_setup is the one QP name that is not flat (a helper of mpc_controller's choice).
    assert set(jm.qp.__all__) - {"definite_setup"} <= set(jm.__all__)
