"""The simulated robot's TRUE port-Hamiltonian terms, as a :class:`HamiltonianModelLike`.

A planar differential drive with no-slip wheels, written at the body origin (axle centre),
twist zeta = (v, omega) in the body frame (DLFO Sec. 3, 5.3):

- M (6, 6): rigid-body mass matrix of the whole robot at the body origin,
  [[m I, -m [c]x], [m [c]x, I_o]] with c the centre of mass, plus the spinning wheels seen
  through the rolling constraint (omega_{L,R} = (v_x -+ omega_z w / 2) / r):
  M_xx += 2 J_w / r^2 and M_yaw += J_w w^2 / (2 r^2), J_w the axial wheel + rotor inertia.
- D (6, 6): wheel joint damping b seen the same way: D_xx = 2 b / r^2,
  D_yaw = b w^2 / (2 r^2). Dry friction (``frictionloss_nm``) is not linear and is left out;
  the lateral no-slip constraint is enforced by tyre contact, not represented in D.
- g (6, 2): torque mode, a wheel torque tau gives a force tau / r and a yaw torque
  -+ tau w / (2 r): columns (1/r, 0, 0, 0, 0, -+w/(2r)) for (left, right).
  Velocity mode, the speed loop applies tau = (J_loop / alpha) u (+ b omega, which cancels
  the damping, so D = 0 in the wheel directions): g = J_loop / alpha times the torque-mode
  g, the structure of the paper's nominal g0 with eta = J_loop. This treats u as a constant
  torque over the period; in the simulator the set-point is latched, so the torque decays
  by about exp(-dt / alpha) = 0.71 across one 0.05 s period.
- V = 0 on a flat floor (gravity does no work in planar motion).
"""

from __future__ import annotations

import numpy as np

from dlfo.geometry import hat
from dlfo.physics.jackal import torque_input_gain, wheel_reflected
from dlfo.physics.terms import ModelTerms
from dlfo.sim.params import SimParams, loop_inertia, mass_properties

#: Indices of body x velocity and yaw rate in the 6-vector twist.
_VX, _WZ = 0, 5


class TrueDiffDriveModel:
    """True M, D, g of a :class:`~dlfo.sim.robot.SimRobot` (constant in the state).

    Args:
        params: the simulated robot's parameters (the same object given to ``SimRobot``).
    """

    #: The terms do not depend on the state (see :class:`~dlfo.physics.terms.HamiltonianModelLike`).
    constant_terms = True

    def __init__(self, params: SimParams) -> None:
        self.version = f"sim-true-{params.input.mode}"
        w = params.robot.wheels
        r, track, j_w = w.radius_m, w.track_m, w.axial_inertia()
        mass, com, inertia_o = mass_properties(params)
        M = np.zeros((6, 6))  # (6, 6)
        M[:3, :3] = mass * np.eye(3)
        M[:3, 3:] = -mass * hat(com)
        M[3:, :3] = mass * hat(com)
        M[3:, 3:] = inertia_o
        m_vx, m_wz = wheel_reflected(j_w, r, track)
        M[_VX, _VX] += m_vx
        M[_WZ, _WZ] += m_wz
        g = torque_input_gain(r, track)  # (6, 2) columns: left, right
        b = w.damping
        if params.input.mode == "velocity":
            g *= loop_inertia(params) / params.input.time_constant_s
            if params.input.compensate_damping:
                b = 0.0
        D = np.zeros((6, 6))  # (6, 6)
        D[_VX, _VX], D[_WZ, _WZ] = wheel_reflected(b, r, track)
        self.M, self.D, self.g = M, D, g

    def terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        """The constant terms (copies); ``p`` (3,), ``R`` (3, 3), ``zeta`` (6,) are unused."""
        return ModelTerms(
            M=self.M.copy(),
            D=self.D.copy(),
            g=self.g.copy(),
            dV_dp=np.zeros(3),
            dV_dR=np.zeros((3, 3)),
        )
