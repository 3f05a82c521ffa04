"""Registration error metric on 4x4 homogeneous transforms (numpy, float64).

A transform ``T_a_b`` maps coordinates in frame ``b`` into frame ``a``: ``p_a = R p_b + t``.
The SO(3)/SE(3) maps themselves live in :mod:`dlfo.geometry`.
"""

from __future__ import annotations

import numpy as np

from dlfo.geometry import invert_transform, rotation_angle


def transform_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Translation error [m] and rotation error [deg] of ``T_est`` against ``T_true``.

    Computed from ``E = inv(T_true) @ T_est``: ``|t_E|`` and the angle of ``R_E``.
    """
    E = invert_transform(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.rad2deg(rotation_angle(E[:3, :3])))
