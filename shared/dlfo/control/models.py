"""Constant-term port-Hamiltonian models and the Jackal's nominal torque-mode model.

A :class:`ConstantModel` has state-independent body-frame M, D, g and zero potential
(V = 0): the planar wheeled robot of DLFO Sec. 5.1 with the paper's "constant M" assumption
(Sec. 4.2). It implements :class:`dlfo.physics.terms.HamiltonianModelLike`.

Torque-mode input map (inputs u = (tau_L, tau_R) [N m]): only the v_x row (force) and the
omega_z row (yaw torque) of g are non-zero, [1/r, 1/r] and [-w/(2r), w/(2r)].

Dissipation sized physically (a small nominal D lets the robot slide sideways like a
hovercraft under IDA-PBC, because the lateral no-slip constraint exists in this SE(3) model
only as a large lateral damping):
    D_vx = 2 b / r^2           (two wheels, viscous wheel damping b [N m s/rad])
    D_wz = 2 b (w/2)^2 / r^2
    D_vy = D_vz = 320 N s/m    (stand-in for the lateral / vertical contact constraint)
    D_wx = D_wy = 1 N m s/rad
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dlfo.control.errors import ControlInputError
from dlfo.physics.jackal import rigid_body_mass, torque_input_gain, wheel_damping
from dlfo.physics.nominal import NominalParams, make_nominal
from dlfo.physics.params import (
    JACKAL_CONSTRAINT_DAMPING_NSPM,
    JACKAL_INERTIA_KGM2,
    JACKAL_MASS_KG,
    JACKAL_TILT_DAMPING_NMS,
    JACKAL_TRACK_M,
    JACKAL_WHEEL_DAMPING_NMS,
    JACKAL_WHEEL_RADIUS_M,
)
from dlfo.physics.terms import ModelTerms

#: Tolerance on symmetry / definiteness checks (relative).
_SYM_TOL = 1e-9


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


class ConstantModel:
    """Port-Hamiltonian model with constant body-frame M (6, 6), D (6, 6), g (6, m) and V = 0.

    Args:
        M: (6, 6) symmetric positive-definite generalized mass [kg | kg m^2 blocks].
        D: (6, 6) symmetric positive semi-definite dissipation [body wrench per body twist].
        g: (6, m) input gain [body wrench per unit input], full column rank.
        version: short version string carried into control results.

    Raises:
        ControlInputError: wrong shapes, non-symmetric or indefinite M / D, rank-deficient g.
    """

    def __init__(self, M: np.ndarray, D: np.ndarray, g: np.ndarray, version: str = "constant"):
        M, D, g = (np.asarray(x, dtype=np.float64) for x in (M, D, g))
        if M.shape != (6, 6) or D.shape != (6, 6):
            raise ControlInputError(f"M and D must be (6, 6), got {M.shape} and {D.shape}")
        if g.ndim != 2 or g.shape[0] != 6:
            raise ControlInputError(f"g must be (6, m), got {g.shape}")
        for name, A in (("M", M), ("D", D)):
            if not np.allclose(A, A.T, atol=_SYM_TOL * max(1.0, np.abs(A).max())):
                raise ControlInputError(f"{name} is not symmetric")
        if np.linalg.eigvalsh(M).min() <= 0.0:
            raise ControlInputError("M is not positive definite")
        if np.linalg.eigvalsh(D).min() < -_SYM_TOL * max(1.0, np.abs(D).max()):
            raise ControlInputError("D is not positive semi-definite")
        if np.linalg.matrix_rank(g) < g.shape[1]:
            raise ControlInputError("g does not have full column rank")
        self.version = str(version)
        self._terms = ModelTerms(
            M=_readonly(M), D=_readonly(D), g=_readonly(g),
            dV_dp=_readonly(np.zeros(3)), dV_dR=_readonly(np.zeros((3, 3))),
        )
        self.M_inv = _readonly(np.linalg.inv(M))

    @property
    def M(self) -> np.ndarray:
        """(6, 6) generalized mass."""
        return self._terms.M

    @property
    def D(self) -> np.ndarray:
        """(6, 6) dissipation."""
        return self._terms.D

    @property
    def g(self) -> np.ndarray:
        """(6, m) input gain."""
        return self._terms.g

    def terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        """The constant terms (the state arguments are accepted and ignored)."""
        return self._terms

    def __repr__(self) -> str:
        return f"ConstantModel(version={self.version!r}, m={self.M[0, 0]:g}, Jz={self.M[5, 5]:g})"


class JackalTorqueParams(BaseModel):
    """Physical parameters of a diff-drive robot driven by wheel torques (SI units)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mass_kg: float = Field(JACKAL_MASS_KG, gt=0.0)
    #: Isotropic inertia [kg m^2], or (J_x, J_y, J_z).
    inertia_kgm2: float | tuple[float, float, float] = JACKAL_INERTIA_KGM2
    wheel_damping_nms: float = Field(JACKAL_WHEEL_DAMPING_NMS, ge=0.0)
    lateral_damping_nspm: float = Field(JACKAL_CONSTRAINT_DAMPING_NSPM, ge=0.0)
    vertical_damping_nspm: float = Field(JACKAL_CONSTRAINT_DAMPING_NSPM, ge=0.0)
    tilt_damping_nms: float = Field(JACKAL_TILT_DAMPING_NMS, ge=0.0)
    wheel_radius_m: float = Field(JACKAL_WHEEL_RADIUS_M, gt=0.0)
    track_m: float = Field(JACKAL_TRACK_M, gt=0.0)


def jackal_torque_model(
    params: JackalTorqueParams | None = None, version: str = "jackal-torque"
) -> ConstantModel:
    """Constant model of a torque-driven diff-drive base with physically sized damping."""
    prm = params if params is not None else JackalTorqueParams()
    J = np.broadcast_to(np.asarray(prm.inertia_kgm2, dtype=float), (3,))
    if np.any(J <= 0.0):
        raise ControlInputError(f"inertia must be positive, got {prm.inertia_kgm2}")
    M = rigid_body_mass(prm.mass_kg, tuple(J))
    D = wheel_damping(
        prm.wheel_damping_nms, prm.wheel_radius_m, prm.track_m, prm.lateral_damping_nspm,
        prm.vertical_damping_nspm, prm.tilt_damping_nms,
    )
    return ConstantModel(M, D, torque_input_gain(prm.wheel_radius_m, prm.track_m), version)


def nominal_control_model(params: NominalParams | None = None) -> ConstantModel:
    """The nominal model (:func:`dlfo.physics.nominal.make_nominal`; default: the simulated
    Jackal driven by wheel torques, m = 16 kg, J = 0.4 I, b = 0.1 N m s/rad per wheel) as a
    constant control model, version ``nominal``. The configured one, in the configured input
    mode, is :func:`dlfo.config.factories.nominal_control_model`."""
    M, D, g = (params if params is not None else make_nominal()).arrays()
    return ConstantModel(M, D, g, "nominal")


#: A robustness plant: 38 % heavier, 1.5x inertia, 2.5x wheel damping.
HEAVY_JACKAL_PARAMS = JackalTorqueParams(mass_kg=22.0, inertia_kgm2=0.6, wheel_damping_nms=0.25)


def heavy_jackal_model() -> ConstantModel:
    """A heavier Jackal (22 kg, 0.6 I, 0.25 N m s/rad wheels) for model-mismatch tests."""
    return jackal_torque_model(HEAVY_JACKAL_PARAMS, version="heavy")
