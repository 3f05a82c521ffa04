"""Shaped potentials V_d(p_e, R_e) of the IDA-PBC law and their analytic gradients.

Error coordinates (DLFO eq. error_state): p_e = p - p* (world) and R_e = R*^T R.
Every potential returns V_d [J], its gradient dV_d/dp_e (3,) [N] (world frame) and the
Euclidean gradient dV_d/dR_e (3, 3) [J] with respect to the entries of R_e. The control
law maps the latter to a body torque with J_1^T (see :func:`body_torque`).

Parking potential (DLFO eqs. desired_potential_energy_1/terms, Rpe), for pose goals:
    V_d = k_p/2 |p_e|^2 + s(rho) [V_R1 V_R2 + V_R3],   rho = |p_e| (horizontal part)
with R(p_e) = [-p_e/rho, U(-p_e/rho), e3] and the selectors R_D1, R_D2. In the plane R_D1
is I or Rz(pi) (drive forwards or backwards) and R_D2 is Rz(+-pi/2); both are piecewise
constant, so the gradients hold them fixed.

Corrections to the printed appendix, each selectable for comparison:
  * dR(p_e)/dp_ei has a zero third column. The printed R(e_i)/|p_e| - p_ei/|p_e|^2 R(p_e)
    keeps R's constant e3 column; because every matrix it is traced against is a planar
    rotation, the printed gradient carries the spurious term
    -(1/2)(V_R2 + k_R1 V_R1 + k_R2)(1/|p_e| - p_ei/|p_e|^2): singular at the goal, not
    rotation invariant, and it creates false equilibria 0.15-0.78 m from the goal.
  * The bearing terms are multiplied by a C1 radial fade s(rho) = 3x^2 - 2x^3,
    x = rho / rho_0 (s = 1 beyond rho_0). As printed, V_R2 takes every value in [0, 2 k_R1]
    arbitrarily close to the goal and V_R3 jumps by up to 2 k_R2 across the line through
    the goal perpendicular to the goal heading, so the position gradient grows like 1/rho
    and a 20 Hz sampled loop gets kicked through the goal. With the fade, V_d -> 0 and its
    gradient stays bounded (about 3 max(V_B)/rho_0) and tends to 0 at the goal. Inside
    rho_0 the yaw is no longer actively regulated: it keeps the approach heading that the
    outer region has aligned. (Brockett's condition rules out a smooth time-invariant
    asymptotically stable pose feedback; adding a plain yaw term inside rho_0 stalls the
    robot a few cm off the goal, since it has no lateral authority.)

Tracking potential (the paper's fully actuated V_d with a line-of-sight target attitude):
    V_d = k_p/2 |p_e|^2 + k_psi/2 tr(I - R_c^T R_e),  R_c = Rz(chi),
    chi = -atan(k_y e_lat),  e_lat = (R*^T p_e)_y
i.e. the target attitude R_t = R* R_c turns the heading towards the path when the robot is
off to the side. Smooth everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dlfo.control.so3 import cross, exp, log

#: The fixed rotation U = Rz(pi/2) of DLFO eq. Rpe.
U_MAT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
_E3 = np.array([0.0, 0.0, 1.0])
#: Below this horizontal distance to the goal [m] the bearing is undefined.
BEARING_EPS_M = 1e-9
#: Below this norm a selector angle theta_1 / theta_2 [rad] has no direction; use +e3.
SELECTOR_EPS_RAD = 1e-12


@dataclass(frozen=True)
class PotentialValue:
    """V_d [J], dV_d/dp_e (3,) [N] in the world frame, dV_d/dR_e (3, 3) [J]."""

    V: float
    dV_dpe: np.ndarray
    dV_dRe: np.ndarray


@dataclass(frozen=True)
class ParkingSelectors:
    """Piecewise-constant rotations of the parking potential at one state (all (3, 3))."""

    R_pe: np.ndarray
    R_D1: np.ndarray
    R_D2: np.ndarray
    rho: float


def body_torque(R_e: np.ndarray, dV_dRe: np.ndarray) -> np.ndarray:
    """J_1^T map (DLFO eq. Jd_Rd_design): sum_i hat(r_ei)^T dV/dr_ei (3,) [N m].

    r_ei are the rows of R_e. The result is the derivative of V(R_e exp(hat(eps))) at
    eps = 0, the body-frame torque of the potential.
    """
    return cross(dV_dRe, R_e).sum(axis=0)


def smoothstep(x: float) -> tuple[float, float]:
    """C1 fade s(x) = 3x^2 - 2x^3 on [0, 1], 1 beyond; returns (s, ds/dx)."""
    if x >= 1.0:
        return 1.0, 0.0
    return x * x * (3.0 - 2.0 * x), 6.0 * x * (1.0 - x)


def _unit_axis(theta: np.ndarray) -> np.ndarray:
    n = math.sqrt(float(theta @ theta))
    return _E3 if n < SELECTOR_EPS_RAD else theta / n


def parking_selectors(p_e: np.ndarray, R_star: np.ndarray) -> ParkingSelectors:
    """R(p_e), R_D1, R_D2 of DLFO eq. Rpe from the horizontal position error.

    At the goal (rho < BEARING_EPS_M) the bearing -p_e/rho is replaced by the goal heading
    R* e1 (as if approaching from behind on the approach line).
    """
    rho = math.hypot(p_e[0], p_e[1])
    if rho < BEARING_EPS_M:
        n = R_star[:, 0].copy()
        n[2] = 0.0
        n /= np.linalg.norm(n)
    else:
        n = np.array([-p_e[0] / rho, -p_e[1] / rho, 0.0])
    R_pe = np.column_stack((n, U_MAT @ n, _E3))
    half_pi = 0.5 * math.pi
    theta1 = log(U_MAT.T @ R_star.T @ R_pe)
    R_D1 = U_MAT @ exp(_unit_axis(theta1) * half_pi)
    theta2 = log(R_star.T @ R_D1.T @ R_pe)
    R_D2 = exp(_unit_axis(theta2) * half_pi)
    return ParkingSelectors(R_pe=R_pe, R_D1=R_D1, R_D2=R_D2, rho=rho)


def dRpe_dpe(p_e: np.ndarray, rho: float, printed: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Q_1, Q_2 = dR(p_e)/dp_e1, dR(p_e)/dp_e2, each (3, 3) [1/m].

    Correct: Q_i = (1/rho)[-e_i, -U e_i, 0] + (p_ei/rho^3)[p_e, U p_e, 0].
    printed=True: the appendix's R(e_i)/rho - (p_ei/rho^2) R(p_e), whose third column
    (1/rho - p_ei/rho^2) e3 should be zero.
    """
    r = max(rho, BEARING_EPS_M)
    pe = np.array([p_e[0], p_e[1], 0.0])
    Upe = U_MAT @ pe
    out = []
    for i in range(2):
        e = np.zeros(3)
        e[i] = 1.0
        Q = np.zeros((3, 3))
        Q[:, 0] = -e / r + pe[i] * pe / r**3
        Q[:, 1] = -(U_MAT @ e) / r + pe[i] * Upe / r**3
        if printed:
            Q[:, 2] = (1.0 / r - pe[i] / r**2) * _E3
        out.append(Q)
    return out[0], out[1]


def _tr(A: np.ndarray, B: np.ndarray) -> float:
    """tr(A B) for (3, 3) matrices."""
    return float(np.einsum("ij,ji->", A, B))


def parking_potential(
    p_e: np.ndarray, R_e: np.ndarray, R_star: np.ndarray, k_p: float, k_R1: float, k_R2: float,
    fade_radius_m: float | None = 0.3, printed_gradient: bool = False,
) -> PotentialValue:
    """The parking potential, corrected (default) or as printed (fade None, printed_gradient).

    Args:
        p_e: (3,) position error p - p* [m], world frame.
        R_e: (3, 3) attitude error R*^T R.
        R_star: (3, 3) goal attitude.
        k_p: position stiffness [N/m]; k_R1, k_R2: bearing / heading energies [J].
        fade_radius_m: radius rho_0 of the radial fade of the bearing terms; None disables.
        printed_gradient: use the printed appendix dR(p_e)/dp_e (for comparison only).
    """
    sel = parking_selectors(p_e, R_star)
    R = R_star @ R_e
    A = sel.R_D1 @ R                    # R_D1 R*  R_e
    P = sel.R_pe.T @ A                  # R(p_e)^T R_D1 R
    VR1 = 0.5 * (3.0 - _tr(sel.R_D2.T, P))
    B2 = R_star.T @ sel.R_D1.T          # R*^T R_D1^T
    VR2 = 0.5 * k_R1 * (3.0 - _tr(B2, sel.R_pe))
    VR3 = 0.5 * k_R2 * (3.0 - (P[0, 0] + P[1, 1] + P[2, 2]))
    VB = VR1 * VR2 + VR3
    # Position gradients of the bearing terms (appendix traces with Q_i).
    Q1, Q2 = dRpe_dpe(p_e, sel.rho, printed=printed_gradient)
    X1 = sel.R_D2 @ A.T                 # R_D2 R^T R_D1^T
    X3 = A.T                            # R^T R_D1^T
    dVB = np.zeros(3)
    for i, Q in enumerate((Q1, Q2)):
        d1 = -0.5 * _tr(X1, Q)
        d2 = -0.5 * k_R1 * _tr(B2, Q)
        d3 = -0.5 * k_R2 * _tr(X3, Q)
        dVB[i] = VR2 * d1 + VR1 * d2 + d3
    # Rotation gradient: V_R2 dV_R1/dR_e + dV_R3/dR_e (V_R2 does not depend on R_e).
    C = B2 @ sel.R_pe                   # R*^T R_D1^T R(p_e)
    G = -0.5 * VR2 * (C @ sel.R_D2) - 0.5 * k_R2 * C
    V = 0.5 * k_p * float(p_e @ p_e)
    dV = k_p * np.asarray(p_e, dtype=float)
    if fade_radius_m is None:
        return PotentialValue(V + VB, dV + dVB, G)
    s, ds = smoothstep(sel.rho / fade_radius_m)
    if s == 0.0:
        return PotentialValue(V, dV, np.zeros((3, 3)))
    radial = np.array([p_e[0], p_e[1], 0.0]) / sel.rho
    dV = dV + s * dVB + (ds / fade_radius_m) * VB * radial
    return PotentialValue(V + s * VB, dV, s * G)


def tracking_potential(
    p_e: np.ndarray, R_e: np.ndarray, R_star: np.ndarray, k_p: float, k_psi: float, k_y: float,
) -> PotentialValue:
    """The tracking potential with a line-of-sight target attitude (see module docstring).

    Args:
        p_e: (3,) position error [m]; R_e: (3, 3) attitude error; R_star: (3, 3) reference.
        k_p: position stiffness [N/m]; k_psi: attitude energy [J]; k_y: lateral gain [1/m].
    """
    e_lat = float(R_star[:, 1] @ p_e)
    q = k_y * e_lat
    chi = -math.atan(q)
    c, s = math.cos(chi), math.sin(chi)
    Rc = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    dRc = np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])   # dRz/dchi
    Vpsi = 0.5 * k_psi * (3.0 - _tr(Rc.T, R_e))
    dV_dchi = -0.5 * k_psi * _tr(dRc.T, R_e)
    dchi_dpe = (-k_y / (1.0 + q * q)) * R_star[:, 1]
    V = 0.5 * k_p * float(p_e @ p_e) + Vpsi
    dV = k_p * np.asarray(p_e, dtype=float) + dV_dchi * dchi_dpe
    return PotentialValue(V, dV, -0.5 * k_psi * Rc)
