"""Reference plants for examples and tests."""

from __future__ import annotations

import numpy as np

from .model import LinearModel, c2d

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
    h0, (k1, k2), (g1, g2) = np.asarray(p["h0"]), p["k"], p["gamma"]
    T = _TANK_AREA / _OUTLET_AREA * np.sqrt(2.0 * h0 / _G)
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
    return c2d(A, B, C, dt)
