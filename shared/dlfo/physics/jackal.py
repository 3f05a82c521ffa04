"""Nominal physics of the differential-drive Jackal: mass matrix, damping, input gain (numpy).

Body frame x forward, y left, z up, origin at the axle centre; twist order
(v_x, v_y, v_z, omega_x, omega_y, omega_z) [m/s, rad/s]; inputs (left, right). Numbers of
the DLFO paper (Sec. 5.2) in :mod:`dlfo.physics.params`.

A wheel of radius r at y = +/- w/2 rolls without slip, omega_{L,R} = (v_x -+ omega_z w / 2) / r,
so a wheel-joint quantity x (damping b, axial inertia J_w) is seen by the body as
x_vx = 2 x / r^2 on v_x and x_wz = 2 x (w/2)^2 / r^2 on omega_z (:func:`wheel_reflected`), and
a wheel torque tau gives a body force tau / r and a yaw torque -/+ tau w / (2 r)
(:func:`torque_input_gain`).

The controller's constant model (:mod:`dlfo.control.models`), the learner's prior
(:mod:`dlfo.physics.nominal`) and the simulator's true terms (:mod:`dlfo.sim.truth`) build
on these functions.
"""

from __future__ import annotations

import numpy as np

from dlfo.physics.params import (
    JACKAL_CONSTRAINT_DAMPING_NSPM,
    JACKAL_TILT_DAMPING_NMS,
    JACKAL_WHEEL_INERTIA_KGM2,
    JACKAL_WHEEL_TIME_CONSTANT_S,
)

#: Delta-omega input scale eta / alpha [N m s/rad] (paper Sec. 5.2): a wheel-speed loop of
#: time constant alpha driving a wheel of inertia eta applies about eta Delta omega / alpha.
JACKAL_DELTA_OMEGA_GAIN_NMS = JACKAL_WHEEL_INERTIA_KGM2 / JACKAL_WHEEL_TIME_CONSTANT_S


def rigid_body_mass(mass_kg: float, inertia_kgm2: float | tuple[float, float, float]) -> np.ndarray:
    """(6, 6) generalized mass diag(m, m, m, J_x, J_y, J_z) [kg | kg m^2] at the body origin.

    Args:
        mass_kg: total mass m [kg].
        inertia_kgm2: isotropic inertia J [kg m^2], or (J_x, J_y, J_z).
    """
    J = np.broadcast_to(np.asarray(inertia_kgm2, dtype=float), (3,))
    return np.diag([mass_kg] * 3 + list(J))


def wheel_reflected(x: float, wheel_radius_m: float, track_m: float) -> tuple[float, float]:
    """A per-wheel joint quantity x as seen by the body through two no-slip wheels.

    Returns (x_vx, x_wz) = (2 x / r^2, 2 x (w/2)^2 / r^2): e.g. damping b [N m s/rad] ->
    (D_vx [N s/m], D_wz [N m s/rad]), axial inertia J_w [kg m^2] -> (M_vx [kg], M_wz [kg m^2]).
    """
    r, w = wheel_radius_m, track_m
    return 2 * x / r**2, 2 * x * (w / 2) ** 2 / r**2


def torque_input_gain(wheel_radius_m: float, track_m: float) -> np.ndarray:
    """(6, 2) body wrench per wheel torque u = (tau_L, tau_R) [N m].

    Only the v_x row (force) [1/r, 1/r] and the omega_z row (yaw torque) [-w/(2r), w/(2r)]
    are non-zero.
    """
    r, w = wheel_radius_m, track_m
    g = np.zeros((6, 2))
    g[0, :] = 1.0 / r
    g[5, :] = (-w / (2.0 * r), w / (2.0 * r))
    return g


def wheel_damping(
    wheel_damping_nms: float,
    wheel_radius_m: float,
    track_m: float,
    lateral_nspm: float = JACKAL_CONSTRAINT_DAMPING_NSPM,
    vertical_nspm: float | None = None,
    tilt_nms: float = JACKAL_TILT_DAMPING_NMS,
) -> np.ndarray:
    """(6, 6) diagonal dissipation of a diff drive with viscous wheel joints of damping b.

    D_vx = 2 b / r^2 and D_wz = 2 b (w/2)^2 / r^2 (:func:`wheel_reflected`); D_vy
    (``lateral_nspm``) and D_vz (``vertical_nspm``, default the lateral value) [N s/m] stand
    in for the no-slip contact, D_wx = D_wy (``tilt_nms``) [N m s/rad] for the suspension.
    """
    d_vx, d_wz = wheel_reflected(wheel_damping_nms, wheel_radius_m, track_m)
    vertical = lateral_nspm if vertical_nspm is None else vertical_nspm
    return np.diag([d_vx, lateral_nspm, vertical, tilt_nms, tilt_nms, d_wz])
