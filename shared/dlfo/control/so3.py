"""SO(3) maps for the control core: :mod:`dlfo.geometry` with the control core's error type.

The closed forms (hat, vee, Rodrigues exp, log robust near 0 and pi) live in
:mod:`dlfo.geometry`; see there for conventions (R (3, 3) maps body to world,
``hat(w) @ x == cross(w, x)``, log angle in [0, pi]). Here a shape error is reported as
:class:`~dlfo.control.errors.ControlInputError`, as everywhere else in the control core.
"""

from __future__ import annotations

import numpy as np

from dlfo import geometry
from dlfo.control.errors import ControlInputError
from dlfo.geometry import cross, project_to_so3, rot_z, wrap_angle
from dlfo.geometry import yaw_of_matrix as yaw_of

__all__ = ["cross", "exp", "hat", "log", "project_to_so3", "rot_z", "vee", "wrap_angle", "yaw_of"]


def hat(w: np.ndarray) -> np.ndarray:
    """(..., 3) vector -> (..., 3, 3) skew-symmetric matrix (:func:`dlfo.geometry.hat`)."""
    try:
        return geometry.hat(w)
    except ValueError as e:
        raise ControlInputError(str(e)) from None


def vee(W: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrix -> (..., 3) vector of its skew part (:func:`dlfo.geometry.vee`)."""
    try:
        return geometry.vee(W)
    except ValueError as e:
        raise ControlInputError(str(e)) from None


def exp(w: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] -> rotation matrix (3, 3) (:func:`dlfo.geometry.so3_exp`)."""
    try:
        return geometry.so3_exp(w)
    except ValueError as e:
        raise ControlInputError(str(e)) from None


def log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,), angle in [0, pi] (:func:`dlfo.geometry.so3_log`)."""
    try:
        return geometry.so3_log(R)
    except ValueError as e:
        raise ControlInputError(str(e)) from None
