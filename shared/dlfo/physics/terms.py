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
    """Anything that can report its port-Hamiltonian terms at a state.

    Only ``version`` and ``terms`` are required. A model may also offer these optional
    hooks, which consumers look up with ``getattr`` (absent: they fall back to ``terms``);
    each must give the same answer as ``terms`` would, only faster:

    - ``constant_terms: bool``: True when ``terms`` does not depend on the state (M, D, g,
      dV/dp, dV/dR the same everywhere), so that it may be evaluated once per call.
    - ``batch_terms(p, R, zeta) -> (M, D, g, dV_dp, dV_dR)``: the terms at B states at
      once, p (B, 3) world position [m], R (B, 3, 3) body to world, zeta (B, 6) body twist
      (v [m/s], omega [rad/s]); returns float64 numpy arrays M (B, 6, 6), D (B, 6, 6),
      g (B, 6, m), dV_dp (B, 3) [N], dV_dR (B, 3, 3) [J], with the units and frames of
      :class:`ModelTerms`. See :class:`BatchTermsModel`.
    - ``predict_batch(p0, R0, zeta0, u, h, substeps) -> (P, R, zeta)``: the model's own
      open-loop prediction of B rollouts of K zero-order-hold intervals, from p0 (B, 3),
      R0 (B, 3, 3), zeta0 (B, 6) under inputs u (B, K, m) held over intervals of h (B, K)
      seconds, with ``substeps`` integrator steps per interval; returns float64 numpy
      arrays P (B, K + 1, 3) [m], R (B, K + 1, 3, 3) (body to world, on SO(3)) and
      zeta (B, K + 1, 6) body twist, the initial states at index 0. Used where the model's
      dynamics carry more than ``terms`` exposes (a state-dependent M and its dM/dq
      force). See :class:`BatchPredictModel`.
    """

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


class BatchTermsModel(Protocol):
    """A model with the optional ``batch_terms`` hook (see :class:`HamiltonianModelLike`)."""

    def batch_terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(M (B, 6, 6), D (B, 6, 6), g (B, 6, m), dV_dp (B, 3), dV_dR (B, 3, 3)) float64 at
        p (B, 3) [m], R (B, 3, 3) body to world, zeta (B, 6) body twist."""
        ...


class BatchPredictModel(Protocol):
    """A model with the optional ``predict_batch`` hook (see :class:`HamiltonianModelLike`)."""

    def predict_batch(self, p0: np.ndarray, R0: np.ndarray, zeta0: np.ndarray, u: np.ndarray,
                      h: np.ndarray, substeps: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P (B, K + 1, 3), R (B, K + 1, 3, 3), zeta (B, K + 1, 6)) float64 from p0 (B, 3),
        R0 (B, 3, 3), zeta0 (B, 6), inputs u (B, K, m) held over h (B, K) seconds."""
        ...
