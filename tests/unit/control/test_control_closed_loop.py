"""Closed loop on the RK4 plant (1 kHz) with the controller at 20 Hz (zero-order hold)."""

import math

import numpy as np
import pytest

from dlfo.control.ida_pbc import PAPER_SIM_GAINS, IdaPbcController, IdaPbcParams, RawGains
from dlfo.control.models import heavy_jackal_model, nominal_control_model
from dlfo.control.plant import planar_state, simulate
from dlfo.control.references import CircleReference, LemniscateReference, PoseGoal

NOM = nominal_control_model()
STARTS = [(-5, -5, 60), (-5, 5, 45), (5, -5, -120), (5, -5, 120), (6, 0, 90)]
ZERO_GAINS = RawGains(k_p=0, k_R1=0, k_R2=0, k_psi=0, K_dv=0, K_dw=0)


def _start_on(ref, moving):
    s = ref.sample(0.0)
    zeta = np.r_[s.v, s.omega] if moving else np.zeros(6)
    return s.p.copy(), s.R.copy(), zeta


def _rebound(e):
    """Largest rise of the distance above its running minimum after first being < 0.5 m."""
    k = int(np.argmax(e < 0.5))
    assert e[k] < 0.5
    return float(np.max(e[k:] - np.minimum.accumulate(e[k:])))


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_pose_stabilisation_from_five_starts():
    """Corrected law: all five starts within 1 cm / 2 deg in 30 s, no rebound. Ablations on
    the same plant: the printed gradient or no fade each kick the robot back > 5 cm."""
    variants = [IdaPbcParams(), IdaPbcParams(printed_gradient=True), IdaPbcParams(fade=False)]
    ctrls = [IdaPbcController(NOM, v) for v in variants for _ in STARTS]
    x0 = [planar_state(x, y, math.radians(a)) for x, y, a in STARTS] * len(variants)
    log = simulate(NOM, ctrls, [PoseGoal()] * len(ctrls), x0, t_final=30.0)
    for i, start in enumerate(STARTS):
        e = log.position_error_m[i]
        assert e[-1] < 0.01, (start, e[-1])
        assert abs(math.degrees(log.yaw_error_rad[i, -1])) < 2.0, (start, log.yaw_error_rad[i, -1])
        assert _rebound(e) < 0.05, (start, _rebound(e))
        assert np.all(np.isfinite(log.u[i]))
    n = len(STARTS)
    for j in (1, 2):
        rebounds = [_rebound(log.position_error_m[j * n + i]) for i in range(n)]
        assert sum(r > 0.05 for r in rebounds) >= 2, (variants[j], rebounds)


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_tracking_circle_and_lemniscate():
    refs = [CircleReference(), LemniscateReference()] * 2
    params = [IdaPbcParams()] * 2 + [IdaPbcParams(variant="paper", raw_gains=PAPER_SIM_GAINS)] * 2
    ctrls = [IdaPbcController(NOM, p) for p in params]
    log = simulate(NOM, ctrls, refs, [_start_on(r, moving=False) for r in refs], t_final=60.0)
    rmse = []
    for i, ref in enumerate(refs):
        after = log.t >= ref.period_s
        rmse.append(float(np.sqrt(np.mean(log.position_error_m[i, after] ** 2))))
    assert rmse[0] < 0.03 and rmse[1] < 0.03, rmse
    assert all(math.isfinite(r) for r in rmse)
    assert rmse[2] > rmse[0] and rmse[3] > rmse[1], rmse   # printed law, printed gains


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_feedforward_alone_needs_the_desired_momentum_rate():
    """Zero feedback gains, started on the circle at the reference twist: the desired-momentum
    rate keeps the robot within a few cm (lateral slip); the printed "+ pdot*" drifts off."""
    ref = CircleReference()
    rates = ["full", "naive", "printed"]
    ctrls = [IdaPbcController(NOM, IdaPbcParams(raw_gains=ZERO_GAINS, potential="tracking",
                                                momentum_rate=r)) for r in rates]
    log = simulate(NOM, ctrls, [ref] * 3, [_start_on(ref, moving=True)] * 3, t_final=20.0)
    worst = log.position_error_m.max(axis=1)
    assert worst[0] < 0.08, worst
    assert worst[2] > 0.5, worst
    # The hat(w_e) part enters the actuated channels only at second order in the errors.
    assert abs(worst[1] - worst[0]) < 0.01, worst


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_heavy_plant_with_the_nominal_model():
    """Model mismatch (22 kg, 1.5x inertia, 2.5x wheel damping): pose stabilisation still
    converges without rebound; tracking keeps a bounded lag (no integral action)."""
    heavy = heavy_jackal_model()
    starts = STARTS[::2]
    circle = CircleReference()
    refs = [PoseGoal()] * len(starts) + [circle]
    x0 = [planar_state(x, y, math.radians(a)) for x, y, a in starts] + [_start_on(circle, False)]
    log = simulate(heavy, [IdaPbcController(NOM) for _ in refs], refs, x0, t_final=40.0)
    k30 = int(np.argmin(np.abs(log.t - 30.0)))
    for i in range(len(starts)):
        e = log.position_error_m[i]
        assert e[k30] < 0.06 and _rebound(e) < 0.05, (starts[i], e[k30])
        assert abs(math.degrees(log.yaw_error_rad[i, k30])) < 6.0
    rmse = np.sqrt(np.mean(log.position_error_m[-1, log.t >= circle.period_s] ** 2))
    assert rmse < 0.3, rmse
