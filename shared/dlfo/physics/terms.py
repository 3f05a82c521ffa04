"""The contract between a Hamiltonian dynamics model and the controller built on it.

A controller (IDA-PBC, DLFO paper Sec. 4) needs, at the robot's current state, the model's
generalized mass M, dissipation D, input gain g and the gradient of its potential V. Any
model (the nominal one, a learned network, the simulator's true parameters) exposes them
through :class:`HamiltonianModelLike`.

State convention (paper Sec. 3): pose (p, R) in the world frame, p in metres, R in SO(3)
mapping body to world; body twist zeta = (v, omega) with v in m/s and omega in rad/s,
both expressed in the body frame. Generalized momentum is M zeta. Wrench order of the
6-vectors is (force_x, force_y, force_z, torque_x, torque_y, torque_z) in the body frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class ModelTerms:
    """Port-Hamiltonian terms evaluated at one state, float64.

    Attributes:
        M: (6, 6) symmetric positive-definite generalized mass [kg | kg m^2 blocks].
        D: (6, 6) symmetric positive semi-definite dissipation (body wrench per body twist).
        g: (6, m) input gain (body wrench per unit input).
        dV_dp: (3,) gradient of the potential energy w.r.t. world position [N].
        dV_dR: (3, 3) gradient of the potential energy w.r.t. the entries of R [J].
    """

    M: np.ndarray
    D: np.ndarray
    g: np.ndarray
    dV_dp: np.ndarray
    dV_dR: np.ndarray

    @property
    def n_inputs(self) -> int:
        return int(self.g.shape[1])


@runtime_checkable
class HamiltonianModelLike(Protocol):
    """Anything that can report its port-Hamiltonian terms at a state."""

    #: A short human-readable version string ("nominal", "v12", ...).
    version: str

    def terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        """Evaluate the model's terms.

        Args:
            p: (3,) world position [m].
            R: (3, 3) rotation, body to world.
            zeta: (6,) body twist (v [m/s], omega [rad/s]).
        """
        ...
