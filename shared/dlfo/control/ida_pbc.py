"""IDA-PBC energy-shaping control of a port-Hamiltonian wheeled robot (DLFO Sec. 4).

At the current state (p, R, zeta) with the model's terms M, D, g, dV at that state, and the
reference (p*, R*, zeta*, dzeta*/dt), the law (DLFO eq. u_ES_DI) is u = u_ES + u_DI:

    zeta_d  = (R_e^T v*, R_e^T omega*)          desired twist; desired momentum M zeta_d
    b = q^xT dH/dq - p^x zeta + D zeta + d(M zeta_d)/dt - e - K_d (zeta - zeta_d)
    u = g^+ b,   g^+ = (g^T g)^-1 g^T

with q^xT dH/dq = (R^T dV/dp, sum_i hat(r_i)^T dV/dr_i) the model's potential wrench,
p^x zeta = (p_v x w, p_v x v + p_w x w) the gyroscopic wrench of the momentum p = M zeta,
+D zeta cancelling the model's dissipation (the paper's sign), e = J_1^T dV_d/dq_e =
(R^T dV_d/dp_e, sum_i hat(r_ei)^T dV_d/dr_ei) and K_d = diag(K_dv I3, K_dw I3). The term
zeta - zeta_d = M^-1 (p - p*) is dH_d/dp_e, with H_d = V_d + 1/2 (p - p*)^T M^-1 (p - p*).

Desired-momentum rate (M constant over a step): since R_e^T changes at -hat(w_e) R_e^T,
    d(M zeta_d)/dt = M (R_e^T dv*/dt - hat(w_e) R_e^T v*,  R_e^T dw*/dt - hat(w_e) R_e^T w*),
    w_e = w - R_e^T w*.
The printed u_ES has "+ pdot*" (the reference position rate, a velocity) in its place:
with zero feedback gains on the 2 m / 20 s circle that term drives the robot metres off
within 20 s, while the desired-momentum rate keeps it within about 6 cm (lateral slip).
On the exact trajectory the hat(w_e) terms vanish (the turning force then comes from the
gyroscopic term -p^x zeta); off it, their first-order part is lateral.

With two inputs, g^+ realises only the v_x and omega_z parts of b; the rest,
(I - g g^+) b, is the violation of the matching condition g_perp(...) = 0 (DLFO eq.
matching_condition_existence), reported as ``matching_residual``. The law then relies on
the robot's lateral contact constraint (large lateral D) to keep H_d decreasing.

Gains are physical: k_p = m omega_p^2, K_dv = 2 zeta_p m omega_p, k_R2 = k_psi =
J_z omega_R^2, K_dw = 2 zeta_R J_z omega_R, k_R1 = bearing_ratio k_R2, with m = M[0, 0]
and J_z = M[5, 5] read from the model, and re-derived whenever the model (its version)
changes. Scaling M, D and g of a model together (its gauge freedom) then leaves u unchanged.
Two sets: ``parking_gains`` (omega_p 0.8, omega_R 2.74 rad/s, zeta 1: k_p = 10.2 N/m,
K_dv = 25.6 N s/m, k_R2 = 3 J, k_R1 = 12 J, K_dw = 2.2 N m s at 16 kg / 0.4 kg m^2) and
``tracking_gains`` (omega_p 2.5, omega_R 4 rad/s, k_y 2 /m). Both keep K_d dt / m < 1 for
the 20 Hz hold. The paper's simulation gains (1.2, 7, 3, diag(1.2 I, I)) are in units of a
model with M = I: at m = 16 kg they damp the translation at zeta ~ 0.14.

Integral action (pose goals only, "corrected" default): within ``integral_radius_m`` of the
goal and while the robot is stalled, a body forward force f_I' = -k_I e_x (the forward
force the shaped potential demands) is added to b (clamped; reset outside the radius and
on ``reset``). Wheel dry friction otherwise holds the robot where k_p |p_e| falls below
the friction force (2.5 cm on the simulated 22 kg Jackal with 0.02 N m per wheel); with
k_I = 0.3 /s it ends within 1 cm in 30 s. Likewise for the heading: while the robot is
also not turning, a body yaw torque tau_I = -k_psi M_wz int(psi_e) dt accumulates the
yaw error psi_e itself (not the potential's torque: near the goal the faded bearing
terms let the shaped potential's torque vanish away from psi_e = 0). Friction otherwise
leaves up to 1.8 deg of heading error on the exact model, and 0.2 deg with it; scaling
by the model's yaw inertia M_wz keeps the gain independent of the M, D, g gauge of a
learned model.

Variants: "corrected" (default) uses the corrected gradient, the fade, the full
desired-momentum rate and picks the potential by reference kind (parking for a pose goal,
tracking for a trajectory). "paper" is the law as printed: the appendix gradient,
no fade, the parking potential for every reference, and the printed "+ pdot*" (the
reference position rate) where the desired-momentum rate belongs (the choices are
resolved and checked by :class:`~dlfo.control.params.IdaPbcParams`). Individual choices
can be overridden for ablations (``momentum_rate="naive"`` drops only the hat(w_e) terms;
for a planar robot with inputs on v_x and omega_z those enter u only at second order in
the tracking errors, since their first-order part is lateral and g^+ discards it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dlfo.control import scalar as sc
from dlfo.control.errors import ControlInputError
from dlfo.control.params import PAPER_SIM_GAINS as PAPER_SIM_GAINS
from dlfo.control.params import GainParams as GainParams
from dlfo.control.params import IdaPbcParams
from dlfo.control.params import RawGains as RawGains
from dlfo.control.potentials import (
    PotentialValue,
    body_torque,
    parking_potential,
    tracking_potential,
)
from dlfo.control.references import Reference, ReferenceSample
from dlfo.control.so3 import cross
from dlfo.physics.terms import HamiltonianModelLike, ModelTerms


@dataclass(frozen=True)
class ResolvedGains:
    """Gains in physical units for one model (see module docstring)."""

    k_p: float
    k_R1: float
    k_R2: float
    k_psi: float
    k_y: float
    K_dv: float
    K_dw: float
    mass: float
    inertia_z: float


@dataclass(frozen=True)
class ControlResult:
    """Output of one control step.

    Attributes:
        u: (m,) input sent (saturated and rate limited).
        u_unsat: (m,) input before saturation / rate limit.
        saturated: True if ``u`` differs from ``u_unsat``.
        position_error_m: |p - p*| [m].
        yaw_error_rad: heading error yaw - yaw*, in (-pi, pi] [rad].
        wrench: (6,) desired body wrench b.
        matching_residual: (6,) part of b the inputs cannot produce, (I - g g^+) b.
        matching_residual_norm: its norm.
        V_d: shaped potential [J]; H_d: desired Hamiltonian [J].
        potential: "parking" or "tracking".
        model_version: version of the model used.
    """

    u: np.ndarray
    u_unsat: np.ndarray
    saturated: bool
    position_error_m: float
    yaw_error_rad: float
    wrench: np.ndarray
    matching_residual: np.ndarray
    matching_residual_norm: float
    V_d: float
    H_d: float
    potential: str
    model_version: str


def resolve_gains(params: IdaPbcParams, M: np.ndarray, kind: str = "parking") -> ResolvedGains:
    """Physical gains for a model with generalized mass M (6, 6) and potential ``kind``."""
    m, Jz = float(M[0, 0]), float(M[5, 5])
    if params.raw_gains is not None:
        r = params.raw_gains
        return ResolvedGains(r.k_p, r.k_R1, r.k_R2, r.k_psi, r.lateral_gain_per_m,
                             r.K_dv, r.K_dw, m, Jz)
    gp = params.tracking_gains if kind == "tracking" else params.parking_gains
    k_rot = Jz * gp.omega_R**2
    return ResolvedGains(
        k_p=m * gp.omega_p**2, k_R1=gp.bearing_ratio * k_rot, k_R2=k_rot, k_psi=k_rot,
        k_y=gp.lateral_gain_per_m, K_dv=2.0 * gp.zeta_p * m * gp.omega_p,
        K_dw=2.0 * gp.zeta_R * Jz * gp.omega_R, mass=m, inertia_z=Jz,
    )


def _check_state(p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> tuple[np.ndarray, ...]:
    p, R, zeta = (np.asarray(x, dtype=np.float64) for x in (p, R, zeta))
    if p.shape != (3,) or R.shape != (3, 3) or zeta.shape != (6,):
        raise ControlInputError(
            f"state must be p (3,), R (3, 3), zeta (6,); got {p.shape}, {R.shape}, {zeta.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R)) and np.all(np.isfinite(zeta))):
        raise ControlInputError("state contains NaN or inf")
    return p, R, zeta


class IdaPbcController:
    """The IDA-PBC law on a model; stateful only through the rate limiter and the integral
    action at pose goals (both cleared by :meth:`reset`).

    :meth:`compute` evaluates the law on plain floats (:mod:`dlfo.control.scalar`, numpy
    only for the 6x6 products), some 40 us a step besides the model's terms on a 2-core
    machine (the numpy law: about 350 us);
    :meth:`compute_reference` is the same law written with numpy arrays, the reference the
    fast path is tested against. ``fast=False`` makes :meth:`compute` take the reference.

    Args:
        model: anything implementing HamiltonianModelLike (terms evaluated every step at
            the current state).
        params: IdaPbcParams (defaults: corrected law, physical gains).
        fast: evaluate the law on plain floats (default) or with numpy arrays.
    """

    def __init__(self, model: HamiltonianModelLike, params: IdaPbcParams | None = None,
                 fast: bool = True):
        self.params = params if params is not None else IdaPbcParams()
        self.fast = fast
        # the variant's choices, resolved by IdaPbcParams' validation
        self._fade = self.params.fade
        self._printed = self.params.printed_gradient
        self._rate = self.params.momentum_rate
        self._k_int = self.params.integral_gain_per_s
        self._k_yaw = self.params.integral_yaw_gain_per_s2
        self._gains: dict[str, ResolvedGains] = {}
        self._gains_version: str | None = None
        # the last reference sample and model terms seen, with their float lists (fast path)
        self._ref_seen: tuple[ReferenceSample | None, tuple] = (None, ())
        self._terms_seen: tuple[ModelTerms | None, tuple] = (None, ())
        self.set_model(model)
        self.reset()

    # -- model and gains --------------------------------------------------------------
    @property
    def model(self) -> HamiltonianModelLike:
        return self._model

    def set_model(self, model: HamiltonianModelLike) -> None:
        """Swap the model (e.g. a new learned version); gains are re-derived on next step."""
        if not isinstance(model, HamiltonianModelLike):
            raise ControlInputError(f"model must implement HamiltonianModelLike, got {type(model)}")
        self._model = model
        self._gains_version = None

    def gains_for(self, terms: ModelTerms, kind: str = "parking") -> ResolvedGains:
        """Gains for the current model and potential kind, cached per model version."""
        if self._gains_version != self._model.version:
            self._gains, self._gains_version = {}, self._model.version
        if kind not in self._gains:
            self._gains[kind] = resolve_gains(self.params, terms.M, kind)
        return self._gains[kind]

    def reset(self) -> None:
        """Forget the last output (rate limiter) and the integral action's state."""
        self._u_last: np.ndarray | None = None
        self._t_last: float | None = None
        self._z: np.ndarray | None = None  # (6,) integral wrench at a pose goal
        self._t_int: float | None = None

    # -- the law ------------------------------------------------------------------------
    def potential_kind(self, reference: Reference) -> str:
        """Which potential this reference gets under the current parameters."""
        kind = getattr(reference, "kind", None)
        if kind not in ("pose", "trajectory"):
            raise ControlInputError(f"reference.kind must be 'pose' or 'trajectory', got {kind!r}")
        if self.params.potential != "auto":
            return self.params.potential
        if self.params.variant == "paper":
            return "parking"
        return "parking" if kind == "pose" else "tracking"

    def shaped_potential(self, kind: str, p_e: np.ndarray, R_e: np.ndarray,
                         R_star: np.ndarray, gains: ResolvedGains) -> PotentialValue:
        """V_d (scalar [J]) and its analytic gradients at the pose error p_e (3,) world [m],
        R_e = R*^T R (3, 3), for the reference rotation R_star (3, 3)."""
        if kind == "parking":
            return parking_potential(
                p_e, R_e, R_star, gains.k_p, gains.k_R1, gains.k_R2,
                fade_radius_m=self.params.fade_radius_m if self._fade else None,
                printed_gradient=self._printed)
        return tracking_potential(p_e, R_e, R_star, gains.k_p, gains.k_psi, gains.k_y)

    def compute(self, t: float, p: np.ndarray, R: np.ndarray, zeta: np.ndarray,
                reference: Reference) -> ControlResult:
        """One control step at time t [s] and state p (3,) world position [m], R (3, 3)
        body to world, zeta (6,) body twist (v [m/s], omega [rad/s])."""
        if not self.fast:
            return self.compute_reference(t, p, R, zeta, reference)
        return self._compute_fast(t, p, R, zeta, reference)

    def _compute_fast(self, t: float, p: np.ndarray, R: np.ndarray, zeta: np.ndarray,
                      reference: Reference) -> ControlResult:
        """:meth:`compute_reference` on plain floats (3-vectors as 3 floats, 3x3 matrices
        as 9 floats in row-major order; see :mod:`dlfo.control.scalar`); the same results
        to rounding, and the same state (rate limiter, integral action).

        A reference sample or model terms object met again with read-only arrays (a pose
        goal's sample, a constant model's terms) reuses its float lists from the last step.
        """
        if type(p) is not np.ndarray or p.dtype != np.float64:
            p = np.asarray(p, dtype=np.float64)
        if type(R) is not np.ndarray or R.dtype != np.float64:
            R = np.asarray(R, dtype=np.float64)
        if type(zeta) is not np.ndarray or zeta.dtype != np.float64:
            zeta = np.asarray(zeta, dtype=np.float64)
        if p.shape != (3,) or R.shape != (3, 3) or zeta.shape != (6,):
            raise ControlInputError(
                f"state must be p (3,), R (3, 3), zeta (6,); got {p.shape}, {R.shape}, {zeta.shape}")
        pl, Rl, zl = p.tolist(), R.reshape(9).tolist(), zeta.tolist()
        if not all(map(math.isfinite, pl + Rl + zl)):
            raise ControlInputError("state contains NaN or inf")
        t = float(t)
        ref = reference.sample(t)
        terms = self._model.terms(p, R, zeta)
        kind = self.potential_kind(reference)
        gains = self.gains_for(terms, kind)
        # (object, its lists) read and replaced as one attribute: safe between threads;
        # kept only for objects whose arrays are read-only (they cannot change under us)
        seen, lists = self._ref_seen
        if ref is seen:
            rp, Rs, rv, rw, rdv, rdw = lists
        else:
            arrays = (ref.p, ref.R, ref.v, ref.omega, ref.dv, ref.domega)
            rp, Rs, rv, rw, rdv, rdw = lists = tuple(a.reshape(a.size).tolist() for a in arrays)
            if not any(a.flags.writeable for a in arrays):
                self._ref_seen = (ref, lists)
        M = terms.M
        seen, lists = self._terms_seen
        if terms is seen:
            dVp, dVR, g_rows, MT = lists
        else:
            dVp, dVR, g = terms.dV_dp.tolist(), terms.dV_dR.reshape(9).tolist(), terms.g
            g_rows, MT = g.reshape(g.size).tolist(), M.T
            if not (M.flags.writeable or g.flags.writeable or terms.dV_dp.flags.writeable
                    or terms.dV_dR.flags.writeable):
                self._terms_seen = (terms, (dVp, dVR, g_rows, MT))
        p_e = (pl[0] - rp[0], pl[1] - rp[1], pl[2] - rp[2])
        R_e = sc.tmm(Rs, Rl)                                              # R*^T R
        if kind == "parking":
            V, dV_dpe, dV_dRe = sc.parking_potential(
                p_e, Rl, Rs, gains.k_p, gains.k_R1, gains.k_R2,
                fade_radius_m=self.params.fade_radius_m if self._fade else None,
                printed_gradient=self._printed)
        else:
            V, dV_dpe, dV_dRe = sc.tracking_potential(p_e, R_e, Rs, gains.k_p, gains.k_psi,
                                                      gains.k_y)
        # -- the wrench b (see _wrench), zeta_d = (R_e^T v*, R_e^T omega*)
        v0, v1, v2, w0, w1, w2 = zl
        zd_v, zd_w = sc.tmv(R_e, rv), sc.tmv(R_e, rw)
        dz = [v0 - zd_v[0], v1 - zd_v[1], v2 - zd_v[2], w0 - zd_w[0], w1 - zd_w[1], w2 - zd_w[2]]
        if self._rate == "printed":
            dzeta_d = [0.0] * 6
        else:
            a0, a1, a2 = sc.tmv(R_e, rdv)
            c0, c1, c2 = sc.tmv(R_e, rdw)
            if self._rate == "full":                 # w_e = w - R_e^T omega*
                w_e = (dz[3], dz[4], dz[5])
                x0, x1, x2 = sc.cross(w_e, zd_v)
                y0, y1, y2 = sc.cross(w_e, zd_w)
                a0, a1, a2, c0, c1, c2 = a0 - x0, a1 - x1, a2 - x2, c0 - y0, c1 - y1, c2 - y2
            dzeta_d = [a0, a1, a2, c0, c1, c2]
        mom, rate, Mdz = np.array((zl, dzeta_d, dz)).dot(MT).tolist()     # M zeta, M dzeta_d, M dz
        if self._rate == "printed":
            rate = [*sc.mv(Rs, rv), 0.0, 0.0, 0.0]
        Dz = terms.D.dot(zeta).tolist()
        m0, m1, m2, m3, m4, m5 = mom
        # gyroscopic wrench (p_v x w, p_v x v + p_w x w)
        gyro = (m1 * w2 - m2 * w1, m2 * w0 - m0 * w2, m0 * w1 - m1 * w0,
                m1 * v2 - m2 * v1 + m4 * w2 - m5 * w1, m2 * v0 - m0 * v2 + m5 * w0 - m3 * w2,
                m0 * v1 - m1 * v0 + m3 * w1 - m4 * w0)
        pm = (*sc.tmv(Rl, dVp), *sc.body_torque(Rl, dVR))               # model's potential
        e = (*sc.tmv(Rl, dV_dpe), *sc.body_torque(R_e, dV_dRe))         # shaped potential
        Kv, Kw = gains.K_dv, gains.K_dw
        b = [pm[0] - gyro[0] + Dz[0] + rate[0] - e[0] - Kv * dz[0],
             pm[1] - gyro[1] + Dz[1] + rate[1] - e[1] - Kv * dz[1],
             pm[2] - gyro[2] + Dz[2] + rate[2] - e[2] - Kv * dz[2],
             pm[3] - gyro[3] + Dz[3] + rate[3] - e[3] - Kw * dz[3],
             pm[4] - gyro[4] + Dz[4] + rate[4] - e[4] - Kw * dz[4],
             pm[5] - gyro[5] + Dz[5] + rate[5] - e[5] - Kw * dz[5]]
        yaw_err = math.atan2(R_e[3], R_e[0])
        dist = math.sqrt(p_e[0] * p_e[0] + p_e[1] * p_e[1] + p_e[2] * p_e[2])
        if (self._k_int > 0.0 or self._k_yaw > 0.0) and reference.kind == "pose":
            z = self._integral_fast(t, dist, zl, g_rows, e, yaw_err, float(M[5, 5]))
            if z is not None:
                b = [bi + zi for bi, zi in zip(b, z, strict=True)]
        u_raw, ua, u, residual = self._inputs_fast(terms.g, g_rows, b, t)
        H_d = V + 0.5 * (dz[0] * Mdz[0] + dz[1] * Mdz[1] + dz[2] * Mdz[2] + dz[3] * Mdz[3]
                         + dz[4] * Mdz[4] + dz[5] * Mdz[5])
        rnorm = math.sqrt(sum([x * x for x in residual]))
        # positional: the fields in ControlResult's order (u, u_unsat, saturated, position
        # error, yaw error, wrench, matching residual and its norm, V_d, H_d, potential, version)
        return ControlResult(ua, np.array(u_raw), u != u_raw, dist, yaw_err, np.array(b),
                             np.array(residual), rnorm, float(V), float(H_d), kind,
                             self._model.version)

    def _integral_fast(self, t: float, dist: float, zeta: list[float], gf: list[float],
                       e: tuple[float, ...], yaw_err: float, yaw_inertia: float
                       ) -> list[float] | None:
        """:meth:`_integral` on floats; None for no integral wrench (outside the radius)."""
        prm = self.params
        if dist > prm.integral_radius_m:
            self._z, self._t_int = None, None
            return None
        if self._z is None:
            self._z, self._t_int = np.zeros(6), t
        dt = t - self._t_int if self._t_int is not None else 0.0
        if 0.0 < dt <= 1.0 and abs(zeta[0]) <= prm.integral_max_speed_mps:
            frac = prm.integral_limit_fraction * prm.input_limit
            m = len(gf) // 6                             # g (6, m) row-major
            reach = frac * sum([abs(x) for x in gf[:m]])
            z0 = float(self._z[0]) - self._k_int * dt * e[0]
            self._z[0] = min(max(z0, -reach), reach)
            if abs(zeta[5]) <= prm.integral_max_rate_radps:
                reach = frac * sum([abs(x) for x in gf[5 * m:]])
                z5 = float(self._z[5]) - self._k_yaw * yaw_inertia * dt * yaw_err
                self._z[5] = min(max(z5, -reach), reach)
        self._t_int = t
        return self._z.tolist()

    def _inputs_fast(self, g: np.ndarray, gf: list[float], b: list[float], t: float
                     ) -> tuple[list[float], np.ndarray, list[float], list[float]]:
        """:meth:`_inputs` on floats (``gf``: g (6, m) row-major as a list): u = g^+ b
        (closed form for two inputs), saturation, rate limit, and the residual
        (I - g g^+) b. Returns (u_raw, u as an array, u, residual)."""
        if len(gf) == 12:
            x0, y0, x1, y1, x2, y2, x3, y3, x4, y4, x5, y5 = gf
            b0, b1, b2, b3, b4, b5 = b
            a = x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3 + x4 * x4 + x5 * x5      # g^T g
            bb = x0 * y0 + x1 * y1 + x2 * y2 + x3 * y3 + x4 * y4 + x5 * y5
            c = y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3 + y4 * y4 + y5 * y5
            r0 = x0 * b0 + x1 * b1 + x2 * b2 + x3 * b3 + x4 * b4 + x5 * b5     # g^T b
            r1 = y0 * b0 + y1 * b1 + y2 * b2 + y3 * b3 + y4 * b4 + y5 * b5
            det = a * c - bb * bb
            if det == 0.0:
                raise np.linalg.LinAlgError("Singular matrix")
            u0, u1 = (c * r0 - bb * r1) / det, (a * r1 - bb * r0) / det
            u_raw = [u0, u1]
            residual = [b0 - x0 * u0 - y0 * u1, b1 - x1 * u0 - y1 * u1, b2 - x2 * u0 - y2 * u1,
                        b3 - x3 * u0 - y3 * u1, b4 - x4 * u0 - y4 * u1, b5 - x5 * u0 - y5 * u1]
        else:
            ba = np.array(b)
            ua = np.linalg.solve(g.T @ g, g.T @ ba)
            u_raw, residual = ua.tolist(), (ba - g @ ua).tolist()
        lim = self.params.input_limit
        u = [min(max(x, -lim), lim) for x in u_raw]
        rate = self.params.rate_limit_per_s
        if rate is not None and self._u_last is not None and self._t_last is not None \
                and t >= self._t_last:             # time going backwards: a new run
            step = rate * (t - self._t_last)
            u = [min(max(x, lo - step), lo + step)
                 for x, lo in zip(u, self._u_last.tolist(), strict=True)]
        if not all(map(math.isfinite, u_raw)):
            raise ControlInputError("non-finite control: model terms are ill-conditioned")
        ua = np.array(u)
        self._u_last, self._t_last = ua, t
        return u_raw, ua, u, residual

    def compute_reference(self, t: float, p: np.ndarray, R: np.ndarray, zeta: np.ndarray,
                          reference: Reference) -> ControlResult:
        """:meth:`compute` written with numpy arrays (the reference of the fast path)."""
        p, R, zeta = _check_state(p, R, zeta)
        ref = reference.sample(float(t))
        terms = self._model.terms(p, R, zeta)
        kind = self.potential_kind(reference)
        gains = self.gains_for(terms, kind)
        p_e = p - ref.p
        R_e = ref.R.T @ R
        pot = self.shaped_potential(kind, p_e, R_e, ref.R, gains)
        b, dz, e = self._wrench(R, zeta, R_e, ref, terms, pot, gains)
        yaw_err = math.atan2(R_e[1, 0], R_e[0, 0])
        if (self._k_int > 0.0 or self._k_yaw > 0.0) and reference.kind == "pose":
            b = b + self._integral(float(t), float(np.linalg.norm(p_e)), zeta, terms.g, e, yaw_err,
                                   float(terms.M[5, 5]))
        u_raw, u, residual = self._inputs(terms.g, b, float(t))
        H_d = pot.V + 0.5 * float(dz @ terms.M @ dz)
        return ControlResult(
            u=u, u_unsat=u_raw, saturated=bool(np.any(u != u_raw)),
            position_error_m=float(np.linalg.norm(p_e)),
            yaw_error_rad=yaw_err, wrench=b,
            matching_residual=residual, matching_residual_norm=float(np.linalg.norm(residual)),
            V_d=float(pot.V), H_d=H_d, potential=kind, model_version=self._model.version,
        )

    def _wrench(self, R: np.ndarray, zeta: np.ndarray, R_e: np.ndarray, ref: ReferenceSample,
                terms: ModelTerms, pot: PotentialValue, gains: ResolvedGains
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired body wrench b (6,), the twist error zeta - zeta_d (6,) and the shaped
        potential's wrench e (6,)."""
        M, D = terms.M, terms.D
        v, w = zeta[:3], zeta[3:]
        ReT = R_e.T
        zeta_d = np.concatenate((ReT @ ref.v, ReT @ ref.omega))          # (6,)
        rate = self.desired_momentum_rate(w, R_e, ref, M)
        mom = M @ zeta                                                   # (6,) momentum
        gyro = np.concatenate((cross(mom[:3], w),
                               cross(mom[:3], v) + cross(mom[3:], w)))
        pot_model = np.concatenate((R.T @ terms.dV_dp, body_torque(R, terms.dV_dR)))
        e = np.concatenate((R.T @ pot.dV_dpe, body_torque(R_e, pot.dV_dRe)))
        dz = zeta - zeta_d
        Kd = np.array([gains.K_dv] * 3 + [gains.K_dw] * 3)
        b = pot_model - gyro + D @ zeta + rate - e - Kd * dz
        return b, dz, e

    def _integral(self, t: float, dist: float, zeta: np.ndarray, g: np.ndarray, e: np.ndarray,
                  yaw_err: float = 0.0, yaw_inertia: float = 0.0) -> np.ndarray:
        """Integral action at a pose goal: a body forward force f_I and yaw torque tau_I
        added to b, as (6,).

        f_I accumulates k_I f_e dt, f_e = -e_x the forward force the shaped potential
        demands: a constant disturbance in the driving direction (wheel dry friction, a
        slope) that holds the robot short of the goal leaves f_e != 0 at rest, and f_I grows
        until it is overcome. It runs only within ``integral_radius_m`` of the goal (reset
        outside: no windup on the approach) and while |v_x| <= ``integral_max_speed_mps``
        (the robot stalled), clamped to ``integral_limit_fraction`` of the largest forward
        force of the inputs. Acting in the wrench, it reaches the wheels through g^+ like
        the rest of b, so a learned g with a left/right asymmetry does not turn it into a
        yaw torque. tau_I accumulates -k_psi M_wz psi_e dt [N m] under the same gates and
        while |omega_z| <= ``integral_max_rate_radps``, clamped to the same fraction of the
        inputs' largest yaw torque.
        """
        if dist > self.params.integral_radius_m:
            self._z, self._t_int = None, None
            return np.zeros(6)
        if self._z is None:
            self._z, self._t_int = np.zeros(6), t
        dt = t - self._t_int if self._t_int is not None else 0.0
        if 0.0 < dt <= 1.0 and abs(zeta[0]) <= self.params.integral_max_speed_mps:
            frac = self.params.integral_limit_fraction * self.params.input_limit
            reach = frac * float(np.abs(g[0]).sum())
            self._z[0] = float(np.clip(self._z[0] - self._k_int * dt * float(e[0]), -reach, reach))
            if abs(zeta[5]) <= self.params.integral_max_rate_radps:
                reach = frac * float(np.abs(g[5]).sum())
                self._z[5] = float(np.clip(self._z[5] - self._k_yaw * yaw_inertia * dt * yaw_err, -reach, reach))
        self._t_int = t
        return self._z

    def desired_momentum_rate(self, w: np.ndarray, R_e: np.ndarray, ref: ReferenceSample,
                              M: np.ndarray) -> np.ndarray:
        """The (6,) term in place of the printed "pdot*" of u_ES.

        "full": d/dt (M zeta_d) = M (R_e^T dzeta*/dt - hat(w_e) R_e^T zeta*) blockwise, the
        exact rate of the desired momentum along the motion (M constant).
        "naive": M R_e^T dzeta*/dt (R_e held fixed).
        "printed": the reference position rate pdot* = R* v* (world frame, m/s) placed in
        the force slots, literally as printed (dimensionally a velocity, not a force).
        """
        if self._rate == "printed":
            out = np.zeros(6)
            out[:3] = ref.R @ ref.v
            return out
        ReT = R_e.T
        dzeta_d = np.concatenate((ReT @ ref.dv, ReT @ ref.domega))       # (6,)
        if self._rate == "full":
            w_e = w - ReT @ ref.omega
            dzeta_d[:3] -= cross(w_e, ReT @ ref.v)
            dzeta_d[3:] -= cross(w_e, ReT @ ref.omega)
        return M @ dzeta_d

    def _inputs(self, g: np.ndarray, b: np.ndarray, t: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """u = g^+ b, then saturation and rate limit; also (I - g g^+) b."""
        u_raw = np.linalg.solve(g.T @ g, g.T @ b)                       # (g^T g)^-1 g^T b
        residual = b - g @ u_raw
        lim = self.params.input_limit
        u = np.clip(u_raw, -lim, lim)
        rate = self.params.rate_limit_per_s
        if rate is not None and self._u_last is not None and self._t_last is not None \
                and t >= self._t_last:             # time going backwards: a new run
            step = rate * (t - self._t_last)
            u = np.clip(u, self._u_last - step, self._u_last + step)
        if not np.all(np.isfinite(u_raw)):
            raise ControlInputError("non-finite control: model terms are ill-conditioned")
        self._u_last, self._t_last = u, t
        return u_raw, u, residual
