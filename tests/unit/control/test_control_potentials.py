"""Shaped potentials: analytic vs autograd vs finite differences; the printed gradient bug;
continuity of the corrected V_d at the goal."""

import math

import numpy as np
import pytest

from dlfo.control.ida_pbc import IdaPbcParams, resolve_gains
from dlfo.control.models import nominal_control_model
from dlfo.control.potentials import (
    body_torque,
    parking_potential,
    parking_selectors,
    tracking_potential,
)
from dlfo.control.so3 import exp, rot_z
from tests.unit.control.autodiff_oracle import potential_autograd

GAINS = resolve_gains(IdaPbcParams(), nominal_control_model().M)
K = dict(k_p=GAINS.k_p, k_R1=GAINS.k_R1, k_R2=GAINS.k_R2)
FADE = 0.3


def _random_state(rng, rho_max=4.0):
    r = rng.uniform(0.05, rho_max)
    a = rng.uniform(-np.pi, np.pi)
    p_e = np.array([r * math.cos(a), r * math.sin(a), rng.normal() * 0.01])
    R_star = rot_z(rng.uniform(-np.pi, np.pi))
    R_e = rot_z(rng.uniform(-np.pi, np.pi)) @ exp(0.05 * rng.normal(size=3))
    return p_e, R_e, R_star


def _pot(kind, p_e, R_e, R_star, fade=FADE, printed=False):
    if kind == "tracking":
        return tracking_potential(p_e, R_e, R_star, GAINS.k_p, GAINS.k_psi, GAINS.k_y)
    return parking_potential(p_e, R_e, R_star, fade_radius_m=fade, printed_gradient=printed, **K)


def _same_selectors(p_a, p_b, R_star):
    a, b = parking_selectors(p_a, R_star), parking_selectors(p_b, R_star)
    return np.allclose(a.R_D1, b.R_D1) and np.allclose(a.R_D2, b.R_D2)


def _fd_grads(kind, p_e, R_e, R_star, h=1e-6, fade=FADE):
    """Central differences of V in p_e and along R_e exp(hat(eps)) (selectors recomputed)."""
    dp, tau = np.zeros(3), np.zeros(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        dp[i] = (_pot(kind, p_e + e, R_e, R_star, fade).V
                 - _pot(kind, p_e - e, R_e, R_star, fade).V) / (2 * h)
        tau[i] = (_pot(kind, p_e, R_e @ exp(e), R_star, fade).V
                  - _pot(kind, p_e, R_e @ exp(-e), R_star, fade).V) / (2 * h)
    return dp, tau


@pytest.mark.parametrize("kind,fade", [("parking", FADE), ("parking", None), ("tracking", None)])
def test_analytic_gradient_matches_autograd_and_fd(kind, fade):
    rng = np.random.default_rng(10)
    checked = 0
    for _ in range(60):
        p_e, R_e, R_star = _random_state(rng, rho_max=0.6 if fade else 4.0)
        a = _pot(kind, p_e, R_e, R_star, fade)
        b = potential_autograd(kind, p_e, R_e, R_star, GAINS, fade)
        scale = 1.0 + np.abs(a.dV_dpe).max()
        assert a.V == pytest.approx(b.V, abs=1e-12)
        assert np.abs(a.dV_dpe - b.dV_dpe).max() < 1e-9          # autograd: exact to rounding
        assert np.abs(body_torque(R_e, a.dV_dRe) - body_torque(R_e, b.dV_dRe)).max() < 1e-9
        h = 1e-6
        if kind == "parking" and not all(_same_selectors(p_e + d, p_e - d, R_star)
                                         for d in h * np.eye(3)):
            continue  # a selector switch line lies within h: V is not differentiable there
        dp, tau = _fd_grads(kind, p_e, R_e, R_star, h, fade)
        assert np.abs(a.dV_dpe - dp).max() / scale < 1e-6
        assert np.abs(body_torque(R_e, a.dV_dRe) - tau).max() < 1e-6
        checked += 1
    assert checked >= 50


def test_printed_appendix_gradient_is_wrong_and_the_error_is_the_e3_column():
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(200):
        p_e, _, R_star = _random_state(rng)
        p_e[2] = 0.0
        R_e = rot_z(rng.uniform(-np.pi, np.pi))   # planar: every traced matrix has A_33 = 1
        good = _pot("parking", p_e, R_e, R_star, fade=None)
        bad = _pot("parking", p_e, R_e, R_star, fade=None, printed=True)
        if not all(_same_selectors(p_e + d, p_e - d, R_star) for d in 1e-6 * np.eye(3)):
            continue
        fd, _ = _fd_grads("parking", p_e, R_e, R_star, fade=None)
        assert np.abs(good.dV_dpe - fd).max() < 1e-6 * (1 + np.abs(fd).max())
        worst = max(worst, np.abs(bad.dV_dpe - fd).max() / np.abs(fd).max())
        # Predicted spurious term -(1/2)(V_R2 + k_R1 V_R1 + k_R2)(1/rho - p_ei/rho^2).
        sel = parking_selectors(p_e, R_star)
        R = R_star @ R_e
        VR1 = 0.5 * (3 - np.trace(sel.R_D2.T @ sel.R_pe.T @ sel.R_D1 @ R))
        VR2 = 0.5 * K["k_R1"] * (3 - np.trace(R_star.T @ sel.R_D1.T @ sel.R_pe))
        rho = math.hypot(p_e[0], p_e[1])
        pred = -0.5 * (VR2 + K["k_R1"] * VR1 + K["k_R2"]) * (1 / rho - p_e[:2] / rho**2)
        assert np.allclose(bad.dV_dpe[:2] - good.dV_dpe[:2], pred, atol=1e-9)
    assert worst > 1.0   # more than 100 % off somewhere


def test_corrected_potential_continuous_and_lipschitz_at_goal():
    R_star = rot_z(0.4)
    R_e = rot_z(0.7)                                  # heading not along the switching line
    perp = np.array([-math.sin(0.4), math.cos(0.4), 0.0])
    fwd = np.array([math.cos(0.4), math.sin(0.4), 0.0])
    jumps = {}
    for fade in (FADE, None):
        for rho in (1e-1, 1e-2, 1e-3, 1e-4):
            a = _pot("parking", rho * perp + 1e-9 * rho * fwd, R_e, R_star, fade).V
            b = _pot("parking", rho * perp - 1e-9 * rho * fwd, R_e, R_star, fade).V
            jumps[fade, rho] = abs(a - b)
    # As printed: V_R3 jumps by 2 k_R2 |sin| across the line however close to the goal.
    assert all(jumps[None, r] > 1.0 for r in (1e-2, 1e-3, 1e-4))
    # Corrected: the jump vanishes like rho^2 at the goal.
    for r in (1e-2, 1e-3, 1e-4):
        assert jumps[FADE, r] < 3 * (r / FADE) ** 2 * jumps[None, r] + 1e-12
    assert jumps[FADE, 1e-4] < 1e-5
    # Lipschitz at the goal: |V(p_e) - V(0)| <= L |p_e|; the gradient vanishes like rho.
    rng = np.random.default_rng(12)
    V0 = _pot("parking", np.zeros(3), R_e, R_star).V
    for _ in range(200):
        d = rng.normal(size=3)
        d[2] = 0
        d *= rng.uniform(1e-6, 1e-2) / np.linalg.norm(d)
        c = _pot("parking", d, R_e, R_star)
        r = np.linalg.norm(d)
        vb_max = 2 * K["k_R1"] + 2 * K["k_R2"]        # V_R1 <= 2, V_R2 <= k_R1, V_R3 <= 2 k_R2
        assert abs(c.V - V0) <= 0.5 * K["k_p"] * r**2 + 3 * (r / FADE) ** 2 * vb_max
        assert np.linalg.norm(c.dV_dpe) < 2000.0 * np.linalg.norm(d)   # -> 0 at the goal
        p = _pot("parking", d, R_e, R_star, fade=None)
        assert np.linalg.norm(p.dV_dpe) > 10.0 or p.V < 1e-3   # 1/rho forcing as printed


def test_body_torque_is_the_J1_transpose_map():
    rng = np.random.default_rng(13)
    B = rng.normal(size=(3, 3))
    R_e = exp(rng.normal(size=3))
    # V = -1/2 tr(B R_e): dV/dR_e = -1/2 B^T; torque (1/2) vee(B R_e - (B R_e)^T).
    tau = body_torque(R_e, -0.5 * B.T)
    W = B @ R_e
    expected = 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
    assert np.allclose(tau, expected)
