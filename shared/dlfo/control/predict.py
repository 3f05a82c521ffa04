"""Open-loop prediction with any :class:`~dlfo.physics.terms.HamiltonianModelLike`.

The nominal constant model, the simulator's true model and a learned model wrapped in a
:class:`~dlfo.model.adapter.HamiltonianAdapter` share one interface, ``terms(p, R, zeta)``
(M, D, g, dV/dp, dV/dR), and none of them has a prediction method of its own that the
others share (the learned network has ``rollout`` in torch; the numpy models have none).
The optional hooks of that interface (``constant_terms``, ``batch_terms``,
``predict_batch``: see :class:`~dlfo.physics.terms.HamiltonianModelLike`) are looked up
with ``getattr``; this module imports no model. :func:`predict` integrates the
port-Hamiltonian equations those terms define, the ones the plant
(:mod:`dlfo.control.plant`), the learned model (:mod:`dlfo.model.hamiltonian`) and the
IDA-PBC law (:mod:`dlfo.control.ida_pbc`) use:

    p_dot   = R v                       R_dot = R hat(w)          (rows: r_i x w)
    Pv_dot  = Pv x w - R^T dV/dp                 - (D zeta)_v + (g u)_v
    Pw_dot  = Pw x w + Pv x v + sum_i r_i x dV/dr_i - (D zeta)_w + (g u)_w

with momentum P = (Pv, Pw) = M zeta. State: p (3,) world position [m]; R (3, 3) body to
world; zeta = (v, w) (6,) body twist [m/s, rad/s]; inputs u (m,) held constant over each
interval (zero-order hold, as the controller's commands are). Classical RK4 with
``substeps`` steps per interval on (p, R, P); R is re-projected onto SO(3) (SVD) at the end
of each interval.

Which terms are used:

- constant terms (:class:`~dlfo.control.models.ConstantModel`, or any model with
  ``constant_terms`` true: the simulator's :class:`~dlfo.sim.truth.TrueDiffDriveModel`, a
  learned model with constant M, D, g and no learned potential): evaluated once, the
  potential's wrench re-evaluated from R at every stage (exact);
- a model with state-dependent terms and a ``predict_batch`` hook (a learned model: its
  own torch rollout, :func:`dlfo.model.rollout`, same RK4 and substeps), which carries the
  dM/dq terms the ``terms`` interface does not expose (exact for that model);
- any other model: ``terms`` at every stage of every sample (exact when M is constant;
  with a state-dependent M the -1/2 zeta^T dM/dq zeta force is missing). Slow: a Python
  call per stage.

:func:`predict_planar` is the same for a diff drive that rolls without slipping on a flat
floor: the motion reduced to (v_x, w_z) by the contact constraint, for which the
simulator's true model (no lateral damping) is exact; a model with state-dependent terms
is evaluated there by its ``batch_terms`` hook where it has one (a learned model: batched
torch calls), else by ``terms`` per sample. This is what the hot-swap guard
(:mod:`dlfo.control.guard`) uses by default. About 1 ms for 25 rollouts of 10 intervals
with constant terms.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dlfo.control.errors import ControlInputError
from dlfo.control.models import ConstantModel
from dlfo.geometry import cross, project_to_so3
from dlfo.physics.terms import HamiltonianModelLike, ModelTerms

#: Default RK4 steps per hold interval (h = 25 ms at 20 Hz: h rho(M^-1 D) = 0.5 for the
#: nominal model's 320 N s/m lateral damping on 16 kg, far inside RK4's 2.785).
DEFAULT_SUBSTEPS = 2
#: Twist components a planar diff drive keeps: forward speed v_x and yaw rate w_z.
PLANAR_AXES = (0, 5)
#: Default RK4 steps per interval of the planar prediction (no stiff mode left).
PLANAR_SUBSTEPS = 1


@dataclass(frozen=True)
class Prediction:
    """Predicted states at the K + 1 sample instants of B rollouts.

    Attributes:
        p: (B, K + 1, 3) world position [m].
        R: (B, K + 1, 3, 3) rotation, body to world.
        zeta: (B, K + 1, 6) body twist (v [m/s], w [rad/s]).
    """

    p: np.ndarray
    R: np.ndarray
    zeta: np.ndarray

    @property
    def yaw(self) -> np.ndarray:
        """(B, K + 1) heading of the body x axis [rad]."""
        return np.arctan2(self.R[..., 1, 0], self.R[..., 0, 0])


def constant_terms(model: HamiltonianModelLike) -> bool:
    """True when the model's terms do not depend on the state (evaluated once per call):
    its optional ``constant_terms`` flag, else True for a :class:`ConstantModel`."""
    flag = getattr(model, "constant_terms", None)
    if isinstance(flag, bool):
        return flag
    return isinstance(model, ConstantModel)


def _rk4_step(f: Callable[[np.ndarray, np.ndarray], np.ndarray], y: np.ndarray, u: np.ndarray,
              step: np.ndarray) -> np.ndarray:
    """One classical RK4 step of y' = f(y, u) with u held; ``step`` broadcasts against y."""
    k1 = f(y, u)
    k2 = f(y + 0.5 * step * k1, u)
    k3 = f(y + 0.5 * step * k2, u)
    k4 = f(y + step * k3, u)
    return y + (step / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def _check(p0: np.ndarray, R0: np.ndarray, zeta0: np.ndarray, u: np.ndarray,
           dt: float | np.ndarray) -> tuple[np.ndarray, ...]:
    p0, R0, zeta0, u = (np.asarray(a, dtype=np.float64) for a in (p0, R0, zeta0, u))
    B = p0.shape[0] if p0.ndim == 2 else -1
    if p0.shape != (B, 3) or R0.shape != (B, 3, 3) or zeta0.shape != (B, 6):
        raise ControlInputError(f"initial states must be p (B, 3), R (B, 3, 3), zeta (B, 6); got "
                                f"{p0.shape}, {R0.shape}, {zeta0.shape}")
    if u.ndim != 3 or u.shape[0] != B:
        raise ControlInputError(f"inputs must be (B, K, m) with B = {B}, got {u.shape}")
    h = np.broadcast_to(np.asarray(dt, dtype=np.float64), u.shape[:2]).copy()
    if np.any(~(h > 0.0)):
        raise ControlInputError("every hold interval must be positive")
    return p0, R0, zeta0, u, h


def predict(model: HamiltonianModelLike, p0: np.ndarray, R0: np.ndarray, zeta0: np.ndarray,
            u: np.ndarray, dt: float | np.ndarray, substeps: int = DEFAULT_SUBSTEPS) -> Prediction:
    """B open-loop rollouts of K hold intervals each (see the module docstring).

    Args:
        model: any HamiltonianModelLike.
        p0: (B, 3) initial positions [m]; R0: (B, 3, 3) initial rotations (body to world);
            zeta0: (B, 6) initial body twists.
        u: (B, K, m) inputs, u[b, k] held over interval k.
        dt: interval length [s], a scalar or (B, K).
        substeps: RK4 steps per interval.
    Returns:
        the predicted states at the interval ends, with the initial states at index 0.
    """
    if substeps < 1:
        raise ControlInputError("substeps must be >= 1")
    p0, R0, zeta0, u, h = _check(p0, R0, zeta0, u, dt)
    constant = constant_terms(model)
    own = None if constant else getattr(model, "predict_batch", None)
    if own is not None:
        P, Rs, Z = own(p0, R0, zeta0, u, h, substeps)
        return Prediction(np.asarray(P, dtype=np.float64), np.asarray(Rs, dtype=np.float64),
                          np.asarray(Z, dtype=np.float64))
    B, K, _ = u.shape
    if constant:
        t = model.terms(p0[0] if B else np.zeros(3), R0[0] if B else np.eye(3),
                        zeta0[0] if B else np.zeros(6))
        field = _ConstantField(t)
    else:
        field = _StateField(model)
    y = np.concatenate((p0, R0.reshape(B, 9), field.momentum(p0, R0, zeta0)), axis=1)  # (B, 18)
    P, Rs, Z = np.empty((B, K + 1, 3)), np.empty((B, K + 1, 3, 3)), np.empty((B, K + 1, 6))
    P[:, 0], Rs[:, 0], Z[:, 0] = p0, R0, zeta0
    for k in range(K):
        step = (h[:, k] / substeps)[:, None]                                 # (B, 1)
        uk = u[:, k]
        for _ in range(substeps):
            y = _rk4_step(field, y, uk, step)
        y[:, 3:12] = project_to_so3(y[:, 3:12].reshape(B, 3, 3)).reshape(B, 9)
        P[:, k + 1], Rs[:, k + 1] = y[:, :3], y[:, 3:12].reshape(B, 3, 3)
        Z[:, k + 1] = field.twist(y)
    return Prediction(P, Rs, Z)


def _momentum_rate(mom: np.ndarray, zeta: np.ndarray, wrench: np.ndarray) -> np.ndarray:
    """(B, 6) P_dot from the gyroscopic terms plus ``wrench`` (input, damping, potential)."""
    v, w = zeta[:, :3], zeta[:, 3:]
    out = wrench.copy()
    out[:, :3] += cross(mom[:, :3], w)
    out[:, 3:] += cross(mom[:, 3:], w) + cross(mom[:, :3], v)
    return out


def _kinematics(y: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """(B, 12) (p_dot, R_dot rows) for the flat states y (B, 18)."""
    B = y.shape[0]
    R = y[:, 3:12].reshape(B, 3, 3)
    pdot = np.einsum("bij,bj->bi", R, zeta[:, :3])
    Rdot = cross(R, zeta[:, None, 3:]).reshape(B, 9)                         # r_i x w
    return np.concatenate((pdot, Rdot), axis=1)


def _potential_wrench(R: np.ndarray, dV_dp: np.ndarray, dV_dR: np.ndarray) -> np.ndarray:
    """(B, 6) (-R^T dV/dp, sum_i r_i x dV/dr_i): the potential's part of P_dot."""
    f = -np.einsum("bji,bj->bi", R, dV_dp)
    tau = cross(R, dV_dR).sum(axis=1)
    return np.concatenate((f, tau), axis=1)


class _ConstantField:
    def __init__(self, t: ModelTerms) -> None:
        self.M = np.asarray(t.M, dtype=np.float64)
        self.Minv_T = np.ascontiguousarray(np.linalg.inv(self.M).T)
        self.D_T = np.ascontiguousarray(np.asarray(t.D, dtype=np.float64).T)
        self.g_T = np.ascontiguousarray(np.asarray(t.g, dtype=np.float64).T)
        self.dV_dp = np.asarray(t.dV_dp, dtype=np.float64)
        self.dV_dR = np.asarray(t.dV_dR, dtype=np.float64)
        self.has_potential = bool(np.any(self.dV_dp != 0.0) or np.any(self.dV_dR != 0.0))

    def momentum(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> np.ndarray:
        return zeta @ self.M.T

    def twist(self, y: np.ndarray) -> np.ndarray:
        return y[:, 12:] @ self.Minv_T

    def __call__(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        B = y.shape[0]
        mom = y[:, 12:]
        zeta = mom @ self.Minv_T
        v, w = zeta[:, :3], zeta[:, 3:]
        R = y[:, 3:12].reshape(B, 3, 3)
        out = np.empty_like(y)
        out[:, :3] = np.einsum("bij,bj->bi", R, v)                          # R v
        # one batched cross: rows r_i x w (R_dot = R hat(w)), Pv x w, Pv x v, Pw x w
        lhs = np.concatenate((y[:, 3:12], mom[:, :3], mom[:, :3], mom[:, 3:]), 1).reshape(B, 6, 3)
        rhs = np.concatenate((w, w, w, w, v, w), 1).reshape(B, 6, 3)
        c = cross(lhs, rhs)
        out[:, 3:12] = c[:, :3].reshape(B, 9)
        out[:, 12:] = u @ self.g_T - zeta @ self.D_T
        out[:, 12:15] += c[:, 3]
        out[:, 15:] += c[:, 4] + c[:, 5]
        if self.has_potential:
            out[:, 12:] += _potential_wrench(R, np.broadcast_to(self.dV_dp, (B, 3)),
                                             np.broadcast_to(self.dV_dR, (B, 3, 3)))
        return out


class _StateField:
    """Terms at every stage of every sample (M taken as constant over a stage)."""

    def __init__(self, model: HamiltonianModelLike) -> None:
        self.model = model

    def _terms(self, y: np.ndarray, zeta: np.ndarray) -> list[ModelTerms]:
        B = y.shape[0]
        return [self.model.terms(y[b, :3], y[b, 3:12].reshape(3, 3), zeta[b]) for b in range(B)]

    def momentum(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> np.ndarray:
        return np.stack([np.asarray(self.model.terms(p[b], R[b], zeta[b]).M) @ zeta[b]
                         for b in range(p.shape[0])])

    def _zeta(self, y: np.ndarray) -> np.ndarray:
        """zeta = M(q)^-1 P (M read from the terms at zero twist)."""
        out = np.empty((y.shape[0], 6))
        for b in range(y.shape[0]):
            M = np.asarray(self.model.terms(y[b, :3], y[b, 3:12].reshape(3, 3), np.zeros(6)).M)
            out[b] = np.linalg.solve(M, y[b, 12:])
        return out

    def twist(self, y: np.ndarray) -> np.ndarray:
        return self._zeta(y)

    def __call__(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        B = y.shape[0]
        zeta = self._zeta(y)
        terms = self._terms(y, zeta)
        R = y[:, 3:12].reshape(B, 3, 3)
        D = np.stack([np.asarray(t.D) for t in terms])
        g = np.stack([np.asarray(t.g) for t in terms])
        wrench = np.einsum("bij,bj->bi", g, u) - np.einsum("bij,bj->bi", D, zeta)
        wrench += _potential_wrench(R, np.stack([np.asarray(t.dV_dp) for t in terms]),
                                    np.stack([np.asarray(t.dV_dR) for t in terms]))
        return np.concatenate((_kinematics(y, zeta), _momentum_rate(y[:, 12:], zeta, wrench)),
                              axis=1)


def _planar_field_terms(M: np.ndarray, D: np.ndarray, g: np.ndarray, dV_dp: np.ndarray,
                        dV_dR: np.ndarray, R: np.ndarray, s: np.ndarray, u: np.ndarray
                        ) -> np.ndarray:
    """(B, 2) s_dot of the no-slip planar robot, s = (v_x, w_z) (B, 2), from batched or
    shared terms: (S^T M S) s_dot = S^T (gyro - D S s - pot + g u), S = columns v_x, w_z."""
    B = s.shape[0]
    zeta = np.zeros((B, 6))
    zeta[:, 0], zeta[:, 5] = s[:, 0], s[:, 1]
    mom = _mv(M, zeta)
    F = _momentum_rate(mom, zeta, _mv(g, u) - _mv(D, zeta))
    if np.any(dV_dp != 0.0) or np.any(dV_dR != 0.0):
        F += _potential_wrench(R, np.broadcast_to(dV_dp, (B, 3)), np.broadcast_to(dV_dR, (B, 3, 3)))
    ax = list(PLANAR_AXES)
    Ms = M[..., ax, :][..., :, ax]                                           # (..., 2, 2)
    if Ms.ndim == 2:
        return F[:, ax] @ np.linalg.inv(Ms).T
    return np.linalg.solve(Ms, F[:, ax][..., None])[..., 0]


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A (k, n) shared or (B, k, n) per sample, times x (B, n) -> (B, k)."""
    return x @ A.T if A.ndim == 2 else np.einsum("bij,bj->bi", A, x)


class _PlanarTerms:
    """Terms at planar states (p, rot_z(yaw), (v_x, 0, 0, 0, 0, w_z)) for B samples."""

    def __init__(self, model: HamiltonianModelLike) -> None:
        self.model = model
        self.constant = constant_terms(model)
        self.batch = None if self.constant else getattr(model, "batch_terms", None)
        self._fixed: tuple[np.ndarray, ...] | None = None

    def __call__(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> tuple[np.ndarray, ...]:
        if self.constant:
            if self._fixed is None:
                t = self.model.terms(p[0], R[0], zeta[0])
                self._fixed = tuple(np.asarray(a, dtype=np.float64)
                                    for a in (t.M, t.D, t.g, t.dV_dp, t.dV_dR))
            return self._fixed
        if self.batch is not None:
            return tuple(np.asarray(a, dtype=np.float64) for a in self.batch(p, R, zeta))
        ts = [self.model.terms(p[b], R[b], zeta[b]) for b in range(p.shape[0])]
        return tuple(np.stack([np.asarray(getattr(t, n), dtype=np.float64) for t in ts])
                     for n in ("M", "D", "g", "dV_dp", "dV_dR"))


def _rot_z(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(yaw.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def predict_planar(model: HamiltonianModelLike, p0: np.ndarray, R0: np.ndarray,
                   zeta0: np.ndarray, u: np.ndarray, dt: float | np.ndarray,
                   substeps: int = PLANAR_SUBSTEPS) -> Prediction:
    """Like :func:`predict`, for a diff drive on a flat floor with rolling, non-slipping
    wheels: the motion is kept in the (v_x, w_z) subspace, and the contact's reaction (the
    lateral tyre force, the floor's normal force and tilt torques) is whatever holds it
    there. Reduced equations, S the (6, 2) selector of v_x and w_z, zeta = S s:

        (S^T M S) s_dot = S^T (gyro(M zeta, zeta) - D zeta - potential wrench + g u)
        x_dot = v_x cos(yaw),  y_dot = v_x sin(yaw),  yaw_dot = w_z

    exact (Lagrange-d'Alembert) for constant M. It needs no model to represent the no-slip
    constraint as damping: the simulator's true model (no lateral damping) and a learned or
    nominal one (large lateral damping) predict the same kind of motion, and the stiff
    lateral mode is gone (one RK4 step per 20 Hz interval is accurate). The initial state
    is projected: heading from R0, (v_x, w_z) from zeta0, height kept; tilt and slip
    dropped. Returns R = rot_z(yaw) and zeta = (v_x, 0, 0, 0, 0, w_z) after index 0.
    """
    if substeps < 1:
        raise ControlInputError("substeps must be >= 1")
    p0, R0, zeta0, u, h = _check(p0, R0, zeta0, u, dt)
    B, K, _ = u.shape
    terms = _PlanarTerms(model)
    y = np.empty((5, B))                                                     # x, y, yaw, v_x, w_z
    y[0], y[1] = p0[:, 0], p0[:, 1]
    y[2] = np.arctan2(R0[:, 1, 0], R0[:, 0, 0])
    y[3], y[4] = zeta0[:, 0], zeta0[:, 5]
    z0 = p0[:, 2]
    field = _ConstantPlanarField(terms(p0[:1], R0[:1], zeta0[:1])) if terms.constant else None

    def general(y: np.ndarray, uk: np.ndarray) -> np.ndarray:
        R = _rot_z(y[2])
        zeta = np.zeros((B, 6))
        zeta[:, 0], zeta[:, 5] = y[3], y[4]
        M, D, g, dV_dp, dV_dR = terms(np.stack((y[0], y[1], z0), axis=1), R, zeta)
        out = np.empty_like(y)
        out[0] = y[3] * np.cos(y[2])
        out[1] = y[3] * np.sin(y[2])
        out[2] = y[4]
        out[3:] = _planar_field_terms(M, D, g, dV_dp, dV_dR, R, y[3:].T, uk.T).T
        return out

    f = field if field is not None else general
    Y = np.empty((K + 1, 5, B))
    Y[0] = y
    for k in range(K):
        step = h[:, k] / substeps                                            # (B,)
        uk = np.ascontiguousarray(u[:, k].T)                                 # (m, B)
        for _ in range(substeps):
            y = _rk4_step(f, y, uk, step)
        Y[k + 1] = y
    Y = Y.transpose(2, 0, 1)                                                 # (B, K + 1, 5)
    P = np.empty((B, K + 1, 3))
    P[..., :2], P[..., 2] = Y[..., :2], z0[:, None]
    Rs = _rot_z(Y[..., 2])
    Z = np.zeros((B, K + 1, 6))
    Z[..., 0], Z[..., 5] = Y[..., 3], Y[..., 4]
    P[:, 0], Rs[:, 0], Z[:, 0] = p0, R0, zeta0
    return Prediction(P, Rs, Z)


class _ConstantPlanarField:
    """The reduced field for constant terms in closed form, on (5, B) states, (m, B) inputs.

    With zeta = (v, 0, 0, 0, 0, w): S^T gyro = (Pv_y w, -Pv_y v), Pv_y = M_10 v + M_15 w.
    """

    def __init__(self, t: tuple[np.ndarray, ...]) -> None:
        M, D, g, dV_dp, dV_dR = t
        ax = list(PLANAR_AXES)
        self.Ms_inv = np.linalg.inv(M[np.ix_(ax, ax)])
        self.Ds = D[np.ix_(ax, ax)]
        self.Gs = g[ax]                                                      # (2, m)
        self.m10, self.m15 = float(M[1, 0]), float(M[1, 5])
        self.dV_dp, self.dV_dR = dV_dp, dV_dR
        self.has_potential = bool(np.any(dV_dp != 0.0) or np.any(dV_dR != 0.0))

    def __call__(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        v, w = y[3], y[4]
        a = self.m10 * v + self.m15 * w
        F = self.Gs @ u - self.Ds @ y[3:]
        F[0] += a * w
        F[1] -= a * v
        if self.has_potential:
            B = y.shape[1]
            F += _potential_wrench(_rot_z(y[2]), np.broadcast_to(self.dV_dp, (B, 3)),
                                   np.broadcast_to(self.dV_dR, (B, 3, 3)))[:, list(PLANAR_AXES)].T
        out = np.empty_like(y)
        out[0] = v * np.cos(y[2])
        out[1] = v * np.sin(y[2])
        out[2] = w
        out[3:] = self.Ms_inv @ F
        return out

