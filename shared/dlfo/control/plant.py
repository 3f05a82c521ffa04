"""A batched port-Hamiltonian plant (RK4) and a zero-order-hold closed-loop simulator.

Plant (DLFO eq. port_hamiltonian_form with constant M, D, g and V = 0), for B robots:
    pdot = R v,   Rdot = R hat(w),
    d(p_v)/dt = p_v x w - D_v. zeta + g_v u,
    d(p_w)/dt = p_v x v + p_w x w - D_w. zeta + g_w u,      zeta = M^-1 (p_v, p_w).
Integrated with classical RK4 at ``dt`` (default 1 kHz) on (p, R, momentum); R is
re-orthonormalised (SVD) every ``reorthonormalise_every`` steps. With D = 0 and u = 0 the
energy 1/2 zeta^T M zeta is conserved to the RK4 truncation error.

The simulator holds each controller output for ``control_dt`` (default 20 Hz), the way the
controller runs on the robot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dlfo.control.errors import ControlInputError
from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.models import ConstantModel
from dlfo.control.references import Reference
from dlfo.geometry import cross, project_to_so3, rot_z

#: Default plant integration step [s] (1 kHz).
DEFAULT_PLANT_DT_S = 1e-3
#: Default controller period [s] (20 Hz zero-order hold).
DEFAULT_CONTROL_DT_S = 0.05
#: Default number of RK4 steps between re-orthonormalisations of R.
DEFAULT_REORTHO_STEPS = 50


@dataclass
class PlantState:
    """Batched state: p (B, 3) [m], R (B, 3, 3), zeta (B, 6) body twist."""

    p: np.ndarray
    R: np.ndarray
    zeta: np.ndarray


def planar_state(x: float, y: float, yaw: float, v: float = 0.0, omega: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One planar state: (p (3,), R (3, 3), zeta (6,)) with forward speed v, yaw rate omega."""
    return (np.array([x, y, 0.0]), rot_z(yaw), np.array([v, 0.0, 0.0, 0.0, 0.0, omega]))


class PortHamiltonianPlant:
    """B copies of a ConstantModel robot integrated together.

    Args:
        model: the plant's true constant terms.
        dt: RK4 step [s].
        reorthonormalise_every: RK4 steps between SVD re-projections of R.
    """

    def __init__(self, model: ConstantModel, dt: float = DEFAULT_PLANT_DT_S,
                 reorthonormalise_every: int = DEFAULT_REORTHO_STEPS):
        if dt <= 0.0 or reorthonormalise_every < 1:
            raise ControlInputError("dt must be > 0 and reorthonormalise_every >= 1")
        self.model, self.dt, self.reortho = model, float(dt), int(reorthonormalise_every)
        self._Minv_T = np.ascontiguousarray(model.M_inv.T)
        self._D_T = np.ascontiguousarray(model.D.T)
        self._g_T = np.ascontiguousarray(model.g.T)
        self._steps = 0
        self.t = 0.0

    def reset(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray, t: float = 0.0) -> None:
        """Set the state: p (B, 3), R (B, 3, 3), zeta (B, 6)."""
        p, R, zeta = (np.array(a, dtype=float) for a in (p, R, zeta))
        B = p.shape[0]
        if p.shape != (B, 3) or R.shape != (B, 3, 3) or zeta.shape != (B, 6):
            raise ControlInputError(f"bad batched state shapes {p.shape}, {R.shape}, {zeta.shape}")
        # Flat state y = (p (3), rows of R (9), momentum M zeta (6)), shape (B, 18).
        self._y = np.concatenate((p, R.reshape(B, 9), zeta @ self.model.M.T), axis=1)
        self.t, self._steps = float(t), 0

    @property
    def p(self) -> np.ndarray:
        """(B, 3) world position [m]."""
        return self._y[:, 0:3]

    @property
    def R(self) -> np.ndarray:
        """(B, 3, 3) attitude, body to world."""
        return self._y[:, 3:12].reshape(-1, 3, 3)

    @property
    def momentum(self) -> np.ndarray:
        """(B, 6) generalized momentum M zeta."""
        return self._y[:, 12:18]

    @property
    def zeta(self) -> np.ndarray:
        """(B, 6) body twist."""
        return self.momentum @ self._Minv_T

    @property
    def state(self) -> PlantState:
        return PlantState(self.p.copy(), self.R.copy(), self.zeta)

    def energy(self) -> np.ndarray:
        """(B,) kinetic energy 1/2 zeta^T M zeta [J]."""
        return 0.5 * np.einsum("bi,bi->b", self.momentum, self.zeta)

    def _deriv(self, y: np.ndarray, force: np.ndarray) -> np.ndarray:
        """dy/dt (B, 18) for the flat state y (B, 18) and input wrench force (B, 6)."""
        B = y.shape[0]
        mom = y[:, 12:18]
        zeta = mom @ self._Minv_T                              # (B, 6)
        v, w = zeta[:, :3], zeta[:, 3:]
        out = np.empty_like(y)
        out[:, 0:3] = np.einsum("bij,bj->bi", y[:, 3:12].reshape(B, 3, 3), v)   # R v
        # One batched cross: rows r_i x w (Rdot = R hat(w)), p_v x w, p_v x v, p_w x w.
        lhs = np.concatenate((y[:, 3:12], mom[:, :3], mom[:, :3], mom[:, 3:]), 1)
        rhs = np.concatenate((w, w, w, w, v, w), 1)
        c = cross(lhs.reshape(B, 6, 3), rhs.reshape(B, 6, 3))  # (B, 6, 3)
        out[:, 3:12] = c[:, :3].reshape(B, 9)
        out[:, 12:18] = force - zeta @ self._D_T
        out[:, 12:15] += c[:, 3]
        out[:, 15:18] += c[:, 4] + c[:, 5]
        return out

    def step(self, u: np.ndarray, n_steps: int = 1) -> None:
        """Advance n_steps RK4 steps holding the inputs u (B, m) constant."""
        force = np.asarray(u, dtype=float) @ self._g_T         # (B, 6) input wrench
        h = self.dt
        y = self._y
        for _ in range(int(n_steps)):
            k1 = self._deriv(y, force)
            k2 = self._deriv(y + (0.5 * h) * k1, force)
            k3 = self._deriv(y + (0.5 * h) * k2, force)
            k4 = self._deriv(y + h * k3, force)
            y = y + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
            self._steps += 1
            if self._steps % self.reortho == 0:
                y[:, 3:12] = project_to_so3(y[:, 3:12].reshape(-1, 3, 3)).reshape(-1, 9)
        self._y = y
        self.t += n_steps * h


@dataclass
class ClosedLoopLog:
    """Closed-loop trace sampled at the control rate (N samples, B robots).

    t (N,) [s]; p (B, N, 3) [m]; yaw (B, N) [rad]; ref_p (B, N, 3); ref_yaw (B, N);
    u (B, N, m); saturated (B, N); position_error_m (B, N); yaw_error_rad (B, N);
    V_d, H_d, matching_residual_norm (B, N).
    """

    t: np.ndarray
    p: np.ndarray
    yaw: np.ndarray
    ref_p: np.ndarray
    ref_yaw: np.ndarray
    u: np.ndarray
    saturated: np.ndarray
    position_error_m: np.ndarray
    yaw_error_rad: np.ndarray
    V_d: np.ndarray
    H_d: np.ndarray
    matching_residual_norm: np.ndarray


def simulate(plant_model: ConstantModel, controllers: Sequence[IdaPbcController],
             references: Sequence[Reference],
             initial_states: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
             t_final: float, control_dt: float = DEFAULT_CONTROL_DT_S,
             plant_dt: float = DEFAULT_PLANT_DT_S) -> ClosedLoopLog:
    """Run B closed loops (controller i, reference i, start i) on one batched plant.

    Each controller sees its robot's state at the sample instants and its output is held
    for control_dt. Returns the trace at the sample instants (before each hold).
    """
    B = len(controllers)
    if not (len(references) == len(initial_states) == B) or B == 0:
        raise ControlInputError("controllers, references and initial_states must match in length")
    n_hold = int(round(control_dt / plant_dt))
    if n_hold < 1 or abs(n_hold * plant_dt - control_dt) > 1e-9:
        raise ControlInputError("control_dt must be a whole multiple of plant_dt")
    plant = PortHamiltonianPlant(plant_model, dt=plant_dt)
    plant.reset(*(np.stack(a) for a in zip(*initial_states, strict=True)))
    for c in controllers:
        c.reset()
    N = int(round(t_final / control_dt)) + 1
    m = plant_model.g.shape[1]
    rec = {k: np.zeros((B, N)) for k in ("yaw", "ref_yaw", "err", "yerr", "V", "H", "res", "sat")}
    P, RP, U = np.zeros((B, N, 3)), np.zeros((B, N, 3)), np.zeros((B, N, m))
    ts = np.arange(N) * control_dt
    for k, t in enumerate(ts):
        zeta = plant.zeta
        u = np.zeros((B, m))
        for i in range(B):
            res = controllers[i].compute(t, plant.p[i], plant.R[i], zeta[i], references[i])
            ref = references[i].sample(t)
            u[i] = res.u
            P[i, k], RP[i, k], U[i, k] = plant.p[i], ref.p, res.u
            vals = (np.arctan2(plant.R[i, 1, 0], plant.R[i, 0, 0]), ref.yaw,
                    res.position_error_m, res.yaw_error_rad, res.V_d, res.H_d,
                    res.matching_residual_norm, float(res.saturated))
            for key, val in zip(rec, vals, strict=False):
                rec[key][i, k] = val
        if k < N - 1:
            plant.step(u, n_hold)
    return ClosedLoopLog(ts, P, rec["yaw"], RP, rec["ref_yaw"], U, rec["sat"].astype(bool),
                         rec["err"], rec["yerr"], rec["V"], rec["H"], rec["res"])
