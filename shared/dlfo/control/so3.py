"""SO(3) maps for the control core: :mod:`dlfo.geometry` with the control core's error type.

The closed forms (hat, vee, Rodrigues exp, log robust near 0 and pi) live in
:mod:`dlfo.geometry`; see there for conventions (R (3, 3) maps body to world,
``hat(w) @ x == cross(w, x)``, log angle in [0, pi]). Here a shape error is reported as
:class:`~dlfo.control.errors.ControlInputError`, as everywhere else in the control core.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from dlfo import geometry
from dlfo.control.errors import ControlInputError
from dlfo.geometry import cross, project_to_so3, rot_z, wrap_angle
from dlfo.geometry import yaw_of_matrix as yaw_of

__all__ = ["cross", "exp", "hat", "log", "project_to_so3", "rot_z", "vee", "wrap_angle", "yaw_of"]


def _control_errors(fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
    """``fn`` with its shape errors (``ValueError``) raised as ``ControlInputError``."""

    @functools.wraps(fn)
    def checked(a: np.ndarray) -> np.ndarray:
        try:
            return fn(a)
        except ValueError as e:
            raise ControlInputError(str(e)) from None

    return checked


#: (..., 3) vector -> (..., 3, 3) skew-symmetric matrix.
hat = _control_errors(geometry.hat)
#: (..., 3, 3) matrix -> (..., 3) vector of its skew part.
vee = _control_errors(geometry.vee)
#: Rotation vector (3,) [rad] -> rotation matrix (3, 3).
exp = _control_errors(geometry.so3_exp)
#: Rotation matrix (3, 3) -> rotation vector (3,), angle in [0, pi].
log = _control_errors(geometry.so3_log)
