"""The control law's 3-D geometry and shaped potentials on plain Python floats.

A control step works on 3-vectors and 3x3 rotations, where a numpy call (about 1 us each)
costs far more than its arithmetic (about 20 ns a float operation). These are the
scalar twins of :mod:`dlfo.control.potentials` and of the SO(3) maps of
:mod:`dlfo.geometry`, used by the controller's fast path
(:meth:`dlfo.control.ida_pbc.IdaPbcController.compute`); the numpy functions remain the
reference they are tested against (same formulas, same branches, same thresholds; the
results agree to rounding).

Representation: a vector is a 3-tuple of floats, a 3x3 matrix a 9-tuple in row-major order
(``A[3 * i + j]`` is row i, column j). Frames and units as in
:mod:`dlfo.control.potentials`: p_e = p - p* world [m], R_e = R*^T R, R* the reference
attitude (body to world); V_d [J], dV_d/dp_e (3,) [N] world frame, dV_d/dR_e (3, 3) [J].
"""

from __future__ import annotations

import math

from dlfo.control.potentials import BEARING_EPS_M, SELECTOR_EPS_RAD
from dlfo.geometry import NEAR_PI_RAD, SMALL_ANGLE_RAD

Vec = tuple[float, float, float]
Mat = tuple[float, float, float, float, float, float, float, float, float]

#: U = Rz(pi/2) of DLFO eq. Rpe.
U: Mat = (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
ZERO3: Mat = (0.0,) * 9  # type: ignore[assignment]
_HALF_PI = 0.5 * math.pi


def mm(A: Mat, B: Mat) -> Mat:
    """A B."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8)


def tmm(A: Mat, B: Mat) -> Mat:
    """A^T B."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (a0 * b0 + a3 * b3 + a6 * b6, a0 * b1 + a3 * b4 + a6 * b7, a0 * b2 + a3 * b5 + a6 * b8,
            a1 * b0 + a4 * b3 + a7 * b6, a1 * b1 + a4 * b4 + a7 * b7, a1 * b2 + a4 * b5 + a7 * b8,
            a2 * b0 + a5 * b3 + a8 * b6, a2 * b1 + a5 * b4 + a8 * b7, a2 * b2 + a5 * b5 + a8 * b8)


def mmt(A: Mat, B: Mat) -> Mat:
    """A B^T."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return (a0 * b0 + a1 * b1 + a2 * b2, a0 * b3 + a1 * b4 + a2 * b5, a0 * b6 + a1 * b7 + a2 * b8,
            a3 * b0 + a4 * b1 + a5 * b2, a3 * b3 + a4 * b4 + a5 * b5, a3 * b6 + a4 * b7 + a5 * b8,
            a6 * b0 + a7 * b1 + a8 * b2, a6 * b3 + a7 * b4 + a8 * b5, a6 * b6 + a7 * b7 + a8 * b8)


def transpose(A: Mat) -> Mat:
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


def mv(A: Mat, x: Vec) -> Vec:
    """A x."""
    x0, x1, x2 = x
    return (A[0] * x0 + A[1] * x1 + A[2] * x2, A[3] * x0 + A[4] * x1 + A[5] * x2,
            A[6] * x0 + A[7] * x1 + A[8] * x2)


def tmv(A: Mat, x: Vec) -> Vec:
    """A^T x."""
    x0, x1, x2 = x
    return (A[0] * x0 + A[3] * x1 + A[6] * x2, A[1] * x0 + A[4] * x1 + A[7] * x2,
            A[2] * x0 + A[5] * x1 + A[8] * x2)


def cross(a: Vec, b: Vec) -> Vec:
    a0, a1, a2 = a
    b0, b1, b2 = b
    return (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)


def tr(A: Mat, B: Mat) -> float:
    """tr(A B) = sum_ij A_ij B_ji."""
    return (A[0] * B[0] + A[1] * B[3] + A[2] * B[6] + A[3] * B[1] + A[4] * B[4] + A[5] * B[7]
            + A[6] * B[2] + A[7] * B[5] + A[8] * B[8])


def body_torque(R_e: Mat, G: Mat) -> Vec:
    """sum_i hat(r_ei)^T dV/dr_ei = sum_i g_i x r_ei (3,) [N m]: the J_1^T map of
    :func:`dlfo.control.potentials.body_torque`, r_ei the rows of R_e, g_i those of G."""
    g0, g1, g2, g3, g4, g5, g6, g7, g8 = G
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = R_e
    return (g1 * r2 - g2 * r1 + g4 * r5 - g5 * r4 + g7 * r8 - g8 * r7,
            g2 * r0 - g0 * r2 + g5 * r3 - g3 * r5 + g8 * r6 - g6 * r8,
            g0 * r1 - g1 * r0 + g3 * r4 - g4 * r3 + g6 * r7 - g7 * r6)


def quat_to_rotation(q: list[float]) -> Mat:
    """Rotation (row-major 9 floats, body to parent) of the quaternion q = (w, x, y, z) (4
    floats), normalised here, as :func:`dlfo.geometry.quat_to_matrix`; NaN entries for a
    zero or non-finite q (never raises)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not 0.0 < n < math.inf:
        return (math.nan,) * 9  # type: ignore[return-value]
    w, x, y, z = w / n, x / n, y / n, z / n
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def so3_exp(w: Vec) -> Mat:
    """Rodrigues' formula, as :func:`dlfo.geometry.so3_exp`: rotation vector [rad] -> R."""
    x, y, z = w
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if theta < SMALL_ANGLE_RAD:
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta2
    # I + a W + b W^2, W = hat(w), W^2 = w w^T - theta^2 I
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return (1.0 + b * (-yy - zz), -a * z + b * xy, a * y + b * xz,
            a * z + b * xy, 1.0 + b * (-xx - zz), -a * x + b * yz,
            -a * y + b * xz, a * x + b * yz, 1.0 + b * (-xx - yy))


def so3_log(R: Mat) -> Vec:
    """Rotation vector of R, angle in [0, pi], as :func:`dlfo.geometry.so3_log` (same
    three regimes and the same tie-break at pi)."""
    k0, k1, k2 = R[7] - R[5], R[2] - R[6], R[3] - R[1]  # 2 sin(t) a
    s = 0.5 * math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
    c = 0.5 * (R[0] + R[4] + R[8] - 1.0)
    theta = math.atan2(s, c)
    if theta < SMALL_ANGLE_RAD:
        f = 0.5 * (1.0 + theta * theta / 6.0)
        return (f * k0, f * k1, f * k2)
    if math.pi - theta > NEAR_PI_RAD:
        f = theta / (2.0 * math.sin(theta))
        return (f * k0, f * k1, f * k2)
    # near pi: a a^T = (B - cos(t) I) / (1 - cos t), B the symmetric part of R
    d = 1.0 - c
    aat = ((R[0] - c) / d, 0.5 * (R[1] + R[3]) / d, 0.5 * (R[2] + R[6]) / d,
           0.5 * (R[3] + R[1]) / d, (R[4] - c) / d, 0.5 * (R[5] + R[7]) / d,
           0.5 * (R[6] + R[2]) / d, 0.5 * (R[7] + R[5]) / d, (R[8] - c) / d)
    diag = (aat[0], aat[4], aat[8])
    k = diag.index(max(diag))   # the first of the largest, as numpy's argmax
    r = math.sqrt(max(aat[4 * k], 1e-300))
    a0, a1, a2 = aat[k] / r, aat[3 + k] / r, aat[6 + k] / r
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    a0, a1, a2 = a0 / n, a1 / n, a2 / n
    ref = a0 * k0 + a1 * k1 + a2 * k2
    if abs(ref) > 1e-14:
        if ref < 0.0:
            a0, a1, a2 = -a0, -a1, -a2
    else:
        mags = (abs(a0), abs(a1), abs(a2))
        if (a0, a1, a2)[mags.index(max(mags))] < 0.0:
            a0, a1, a2 = -a0, -a1, -a2
    return (theta * a0, theta * a1, theta * a2)


def _quarter_turn(theta: Vec) -> Mat:
    """exp(unit(theta) pi/2) (about +e3 when theta has no direction)."""
    x, y, z = theta
    n = math.sqrt(x * x + y * y + z * z)
    if n < SELECTOR_EPS_RAD:
        return so3_exp((0.0, 0.0, _HALF_PI))
    return so3_exp((x / n * _HALF_PI, y / n * _HALF_PI, z / n * _HALF_PI))


#: exp(+-e3 pi/2) and U exp(+-e3 pi/2), as the numpy selectors compute them.
_QUARTER = {1.0: so3_exp((0.0, 0.0, _HALF_PI)), -1.0: so3_exp((0.0, 0.0, -_HALF_PI))}
_U_QUARTER = {k: mm(U, v) for k, v in _QUARTER.items()}


def _planar_sign(m00: float, m01: float, m10: float, m11: float) -> float:
    """Sign of the e3 axis that ``unit(log(R))`` gives for R = [[m00, m01, 0], [m10, m11,
    0], [0, 0, 1]] (a rotation about e3), through the branches of :func:`so3_log` and the
    selectors' +e3 for a rotation vector without direction."""
    k2 = m10 - m01
    theta = math.atan2(0.5 * abs(k2), 0.5 * (m00 + m11 + 1.0 - 1.0))
    if theta < SMALL_ANGLE_RAD:
        z = 0.5 * (1.0 + theta * theta / 6.0) * k2
    elif math.pi - theta > NEAR_PI_RAD:
        z = (theta / (2.0 * math.sin(theta))) * k2
    else:  # near pi the axis is +e3 unless the skew part reliably says -e3
        return -1.0 if abs(k2) > 1e-14 and k2 < 0.0 else 1.0
    return -1.0 if abs(z) >= SELECTOR_EPS_RAD and z < 0.0 else 1.0


def parking_selectors(pe0: float, pe1: float, R_star: Mat) -> tuple[Mat, Mat, Mat, float]:
    """(R(p_e), R_D1, R_D2, rho) as :func:`dlfo.control.potentials.parking_selectors`.

    For a reference attitude about e3 (every planar reference) the two logarithms are of
    rotations about e3, whose axis sign is all the selectors need; otherwise the general
    so3 maps run."""
    rho = math.hypot(pe0, pe1)
    if rho < BEARING_EPS_M:
        n0, n1 = R_star[0], R_star[3]
        nn = math.sqrt(n0 * n0 + n1 * n1)
        n0, n1 = n0 / nn, n1 / nn
    else:
        n0, n1 = -pe0 / rho, -pe1 / rho
    # columns n, U n, e3 (n horizontal)
    R_pe = (n0, -n1, 0.0, n1, n0, 0.0, 0.0, 0.0, 1.0)
    if R_star[2] == 0.0 and R_star[5] == 0.0 and R_star[6] == 0.0 and R_star[7] == 0.0 \
            and R_star[8] == 1.0:
        c, s = R_star[0], R_star[3]
        # R*^T R_pe, then U^T (R*^T R_pe): rows (m10, m11), (-m00, -m01)
        r1, r4 = R_star[1], R_star[4]
        a00, a01 = c * n0 + s * n1, c * -n1 + s * n0
        a10, a11 = r1 * n0 + r4 * n1, r1 * -n1 + r4 * n0
        sign1 = _planar_sign(a10, a11, -a00, -a01)
        R_D1 = _U_QUARTER[sign1]
        d0, d1, d3, d4 = R_D1[0], R_D1[1], R_D1[3], R_D1[4]
        # R*^T R_D1^T, then times R_pe
        b00, b01 = c * d0 + s * d1, c * d3 + s * d4
        b10, b11 = r1 * d0 + r4 * d1, r1 * d3 + r4 * d4
        sign2 = _planar_sign(b00 * n0 + b01 * n1, b00 * -n1 + b01 * n0,
                             b10 * n0 + b11 * n1, b10 * -n1 + b11 * n0)
        return R_pe, R_D1, _QUARTER[sign2], rho
    theta1 = so3_log(mm(tmm(U, transpose(R_star)), R_pe))     # log(U^T R*^T R_pe)
    R_D1 = mm(U, _quarter_turn(theta1))
    theta2 = so3_log(mm(tmm(R_star, transpose(R_D1)), R_pe))  # log(R*^T R_D1^T R_pe)
    return R_pe, R_D1, _quarter_turn(theta2), rho


def parking_potential(p_e: Vec, R: Mat, R_star: Mat, k_p: float, k_R1: float, k_R2: float,
                      fade_radius_m: float | None = 0.3, printed_gradient: bool = False
                      ) -> tuple[float, Vec, Mat]:
    """(V_d, dV_d/dp_e, dV_d/dR_e) of the parking potential, as
    :func:`dlfo.control.potentials.parking_potential` (which takes R_e = R*^T R; here the
    robot attitude R itself, body to world)."""
    pe0, pe1, pe2 = p_e
    R_pe, R_D1, R_D2, rho = parking_selectors(pe0, pe1, R_star)
    A = mm(R_D1, R)                      # R_D1 R
    P = tmm(R_pe, A)                     # R(p_e)^T R_D1 R
    VR1 = 0.5 * (3.0 - tr(transpose(R_D2), P))
    B2 = tmm(R_star, transpose(R_D1))    # R*^T R_D1^T
    VR2 = 0.5 * k_R1 * (3.0 - tr(B2, R_pe))
    VR3 = 0.5 * k_R2 * (3.0 - (P[0] + P[4] + P[8]))
    VB = VR1 * VR2 + VR3
    # Q_i = dR(p_e)/dp_ei = [[q00, q01, 0], [q10, q11, 0], [0, 0, q22]] and
    # tr(X Q) = X00 Q00 + X01 Q10 + X10 Q01 + X11 Q11 + X22 Q22 for X1, B2 and X3 = A^T
    r = max(rho, BEARING_EPS_M)
    r3 = r ** 3
    ir = 1.0 / r
    X1 = mmt(R_D2, A)                    # R_D2 R^T R_D1^T
    x0, x1, x3, x4, x8 = X1[0], X1[1], X1[3], X1[4], X1[8]
    b0, b1, b3, b4, b8 = B2[0], B2[1], B2[3], B2[4], B2[8]
    c0, c1, c3, c4, c8 = A[0], A[3], A[1], A[4], A[8]
    f1, f2, f3 = -0.5 * VR2, -0.5 * k_R1 * VR1, -0.5 * k_R2
    a = pe0 / r3                         # i = 0
    q00, q10, q01, q11 = -ir + a * pe0, a * pe1, a * -pe1, -ir + a * pe0
    q22 = (ir - pe0 / (r * r)) if printed_gradient else 0.0
    dVB0 = (f1 * (x0 * q00 + x1 * q10 + x3 * q01 + x4 * q11 + x8 * q22)
            + f2 * (b0 * q00 + b1 * q10 + b3 * q01 + b4 * q11 + b8 * q22)
            + f3 * (c0 * q00 + c1 * q10 + c3 * q01 + c4 * q11 + c8 * q22))
    a = pe1 / r3                         # i = 1
    q00, q10, q01, q11 = a * pe0, -ir + a * pe1, ir + a * -pe1, a * pe0
    q22 = (ir - pe1 / (r * r)) if printed_gradient else 0.0
    dVB1 = (f1 * (x0 * q00 + x1 * q10 + x3 * q01 + x4 * q11 + x8 * q22)
            + f2 * (b0 * q00 + b1 * q10 + b3 * q01 + b4 * q11 + b8 * q22)
            + f3 * (c0 * q00 + c1 * q10 + c3 * q01 + c4 * q11 + c8 * q22))
    C = mm(B2, R_pe)                     # R*^T R_D1^T R(p_e)
    D0, D1, D2, D3, D4, D5, D6, D7, D8 = mm(C, R_D2)
    C0, C1, C2, C3, C4, C5, C6, C7, C8 = C
    a, b = -0.5 * VR2, -0.5 * k_R2       # G = a C R_D2 + b C
    V = 0.5 * k_p * (pe0 * pe0 + pe1 * pe1 + pe2 * pe2)
    d0, d1, d2 = k_p * pe0, k_p * pe1, k_p * pe2
    if fade_radius_m is None:
        return V + VB, (d0 + dVB0, d1 + dVB1, d2), (
            a * D0 + b * C0, a * D1 + b * C1, a * D2 + b * C2, a * D3 + b * C3, a * D4 + b * C4,
            a * D5 + b * C5, a * D6 + b * C6, a * D7 + b * C7, a * D8 + b * C8)
    x = rho / fade_radius_m
    if x >= 1.0:
        s, ds = 1.0, 0.0
    else:
        s, ds = x * x * (3.0 - 2.0 * x), 6.0 * x * (1.0 - x)
    if s == 0.0:
        return V, (d0, d1, d2), ZERO3
    f = (ds / fade_radius_m) * VB / rho
    a, b = s * a, s * b
    return (V + s * VB, (d0 + s * dVB0 + f * pe0, d1 + s * dVB1 + f * pe1, d2), (
        a * D0 + b * C0, a * D1 + b * C1, a * D2 + b * C2, a * D3 + b * C3, a * D4 + b * C4,
        a * D5 + b * C5, a * D6 + b * C6, a * D7 + b * C7, a * D8 + b * C8))


def tracking_potential(p_e: Vec, R_e: Mat, R_star: Mat, k_p: float, k_psi: float, k_y: float
                       ) -> tuple[float, Vec, Mat]:
    """(V_d, dV_d/dp_e, dV_d/dR_e) of the tracking potential, as
    :func:`dlfo.control.potentials.tracking_potential`."""
    pe0, pe1, pe2 = p_e
    y0, y1, y2 = R_star[1], R_star[4], R_star[7]            # R* e2
    q = k_y * (y0 * pe0 + y1 * pe1 + y2 * pe2)
    chi = -math.atan(q)
    c, s = math.cos(chi), math.sin(chi)
    Re0, Re1, Re3, Re4, Re8 = R_e[0], R_e[1], R_e[3], R_e[4], R_e[8]
    Vpsi = 0.5 * k_psi * (3.0 - (c * Re0 - s * Re1 + s * Re3 + c * Re4 + Re8))
    dV_dchi = -0.5 * k_psi * (-s * Re0 - c * Re1 + c * Re3 - s * Re4)
    f = dV_dchi * (-k_y / (1.0 + q * q))
    V = 0.5 * k_p * (pe0 * pe0 + pe1 * pe1 + pe2 * pe2) + Vpsi
    h = -0.5 * k_psi
    return (V, (k_p * pe0 + f * y0, k_p * pe1 + f * y1, k_p * pe2 + f * y2),
            (h * c, -h * s, 0.0, h * s, h * c, 0.0, 0.0, 0.0, h))
