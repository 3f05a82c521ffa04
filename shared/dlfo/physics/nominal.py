"""Nominal (prior) port-Hamiltonian models of a differential-drive base.

The learned model is nominal + residual (DLFO paper Sec. 3, Eq. (7)). A nominal model gives
the generalized mass M_bar, dissipation D_bar, input gain g_bar and potential V_bar, all in
the body frame with twist order (v_x, v_y, v_z, omega_x, omega_y, omega_z) and inputs
(left, right).

Input modes:
- ``torque``: u = (tau_L, tau_R) wheel torques [N m]; a wheel torque tau gives a body force
  tau / r and a yaw torque -/+ tau w / (2 r).
- ``velocity``: u = (Delta omega_L, Delta omega_R) [rad/s], the gap between commanded and
  measured wheel speed of a wheel-speed loop with time constant alpha (paper Sec. 5.2): the
  loop's torque is about eta Delta omega / alpha, so g_bar = eta / alpha times the torque map.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator

from dlfo.physics.jackal import (
    JACKAL_DELTA_OMEGA_GAIN_NMS,
    rigid_body_mass,
    torque_input_gain,
    wheel_damping,
)
from dlfo.physics.params import (
    JACKAL_INERTIA_KGM2,
    JACKAL_MASS_KG,
    JACKAL_TRACK_M,
    JACKAL_WHEEL_DAMPING_NMS,
    JACKAL_WHEEL_RADIUS_M,
)

#: The paper's simulation nominal dissipation, D_0 = 1e-3 I (Sec. 5.1).
PAPER_SMALL_DAMPING = 1e-3
#: The paper's real-robot nominal dissipation factor, Lambda_bar = 0.1 I (Sec. 5.2).
PAPER_JACKAL_DAMPING_FACTOR = 0.1

#: The input modes, spelled as the simulator, the messages and the recordings spell them.
InputMode = Literal["torque", "velocity"]
#: Former spellings still found in saved checkpoints.
_LEGACY_INPUT_MODES = {"delta_omega": "velocity"}


class NominalParams(BaseModel):
    """A nominal port-Hamiltonian model, constant in the state.

    Attributes:
        mass: (6, 6) symmetric positive-definite generalized mass [kg | kg m^2].
        damping: (6, 6) symmetric positive-definite dissipation (body wrench per twist).
        gain: (6, m) input gain (body wrench per unit input).
        input_mode: meaning of the inputs (see module docstring).
        gravity_mass_kg: if > 0, V_bar = m g p_z (world z up); 0 means V_bar = 0.
        name: label stored with checkpoints.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mass: list[list[float]]
    damping: list[list[float]]
    gain: list[list[float]]
    input_mode: InputMode = "torque"
    gravity_mass_kg: float = 0.0
    name: str = "nominal"

    @field_validator("input_mode", mode="before")
    @classmethod
    def _legacy_mode(cls, value: object) -> object:
        return _LEGACY_INPUT_MODES.get(value, value) if isinstance(value, str) else value

    @field_validator("mass", "damping")
    @classmethod
    def _spd(cls, value: list[list[float]]) -> list[list[float]]:
        a = np.asarray(value, dtype=np.float64)
        if a.shape != (6, 6):
            raise ValueError(f"expected a 6x6 matrix, got shape {a.shape}")
        if not np.allclose(a, a.T, atol=1e-12):
            raise ValueError("matrix must be symmetric")
        if np.linalg.eigvalsh(a).min() <= 0.0:
            raise ValueError("matrix must be positive definite (a Cholesky factor is learned)")
        return value

    @field_validator("gain")
    @classmethod
    def _gain_shape(cls, value: list[list[float]]) -> list[list[float]]:
        a = np.asarray(value, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] != 6 or a.shape[1] < 1:
            raise ValueError(f"gain must be (6, m) with m >= 1, got shape {a.shape}")
        return value

    @property
    def n_inputs(self) -> int:
        return len(self.gain[0])

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M (6, 6), D (6, 6), g (6, m)) as float64 numpy arrays."""
        return (
            np.asarray(self.mass, dtype=np.float64),
            np.asarray(self.damping, dtype=np.float64),
            np.asarray(self.gain, dtype=np.float64),
        )


def make_nominal(
    robot: Literal["sim", "jackal"] = "sim",
    input_mode: InputMode = "torque",
    damping: Literal["physical", "paper"] = "physical",
    mass_kg: float = JACKAL_MASS_KG,
    inertia_kgm2: float = JACKAL_INERTIA_KGM2,
    wheel_radius_m: float = JACKAL_WHEEL_RADIUS_M,
    track_m: float = JACKAL_TRACK_M,
    wheel_damping_nms: float = JACKAL_WHEEL_DAMPING_NMS,
    gravity: bool = False,
) -> NominalParams:
    """Build a nominal model.

    - ``robot="sim"``: the simulated diff drive; ``damping="physical"`` sizes D from the wheel
      damping (:func:`dlfo.physics.jackal.wheel_damping`), ``damping="paper"`` uses the paper's D_0 = 1e-3 I.
    - ``robot="jackal"``: the real Jackal numbers (paper Sec. 5.2); ``damping="paper"`` uses
      Lambda_bar = 0.1 I (D_bar = 0.01 I), ``"physical"`` the wheel-sized damping.
    - ``input_mode="velocity"`` scales the torque map by eta / alpha (wheel inertia over the
      wheel-loop time constant), i.e. g_bar of paper Sec. 5.2.
    """
    if robot not in ("sim", "jackal"):
        raise ValueError(f"unknown robot {robot!r}; expected 'sim' or 'jackal'")
    input_mode = _LEGACY_INPUT_MODES.get(input_mode, input_mode)  # type: ignore[assignment]
    if input_mode not in ("torque", "velocity"):
        raise ValueError(f"unknown input_mode {input_mode!r}; expected 'torque' or 'velocity'")
    M = rigid_body_mass(mass_kg, inertia_kgm2)
    g = torque_input_gain(wheel_radius_m, track_m)
    if input_mode == "velocity":
        g = g * JACKAL_DELTA_OMEGA_GAIN_NMS
    if damping == "physical":
        D = wheel_damping(wheel_damping_nms, wheel_radius_m, track_m)
    elif damping == "paper":
        d = PAPER_SMALL_DAMPING if robot == "sim" else PAPER_JACKAL_DAMPING_FACTOR**2
        D = d * np.eye(6)
    else:
        raise ValueError(f"unknown damping {damping!r}; expected 'physical' or 'paper'")
    return NominalParams(
        mass=M.tolist(), damping=D.tolist(), gain=g.tolist(), input_mode=input_mode,
        gravity_mass_kg=mass_kg if gravity else 0.0, name=f"{robot}-{input_mode}-{damping}",
    )
