"""The IDA-PBC law at single states: gains, invariances, guards, limits, residual."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from dlfo.control.errors import ControlInputError
from dlfo.control.ida_pbc import GainParams, IdaPbcController, IdaPbcParams
from dlfo.control.models import ConstantModel, heavy_jackal_model, nominal_control_model
from dlfo.control.plant import PortHamiltonianPlant, planar_state
from dlfo.control.references import CircleReference, PoseGoal
from dlfo.control.so3 import exp, rot_z
from tests.unit.control.autodiff_oracle import potential_autograd

NOM = nominal_control_model()


def test_params_forbid_extra_and_validate():
    with pytest.raises(ValidationError):
        IdaPbcParams(k_p=3.0)
    with pytest.raises(ValidationError):
        GainParams(omega=1.0)
    with pytest.raises(ValidationError):
        IdaPbcParams(variant="printed")


def test_gains_are_physical_and_follow_the_model():
    c = IdaPbcController(NOM)
    g = c.gains_for(NOM.terms(np.zeros(3), np.eye(3), np.zeros(6)))
    assert g.k_p == pytest.approx(16 * 0.8**2) and g.K_dv == pytest.approx(2 * 16 * 0.8)
    assert g.k_R2 == pytest.approx(3.0) and g.K_dw == pytest.approx(2 * 0.4 * math.sqrt(7.5))
    gt = c.gains_for(NOM.terms(np.zeros(3), np.eye(3), np.zeros(6)), "tracking")
    assert gt.k_p == pytest.approx(16 * 2.5**2) and gt.k_psi == pytest.approx(0.4 * 16.0)
    heavy = heavy_jackal_model()
    c.set_model(heavy)
    g2 = c.gains_for(heavy.terms(np.zeros(3), np.eye(3), np.zeros(6)))
    assert g2.k_p == pytest.approx(22 * 0.8**2) and g2.k_R2 == pytest.approx(0.6 * 7.5)


@pytest.mark.parametrize("ref", [PoseGoal(1.0, 2.0, 0.3), CircleReference()])
def test_gauge_invariance(ref):
    """Scaling M, D, g of the model together leaves u unchanged (gains scale with M)."""
    scaled = ConstantModel(3.7 * NOM.M, 3.7 * NOM.D, 3.7 * NOM.g, version="scaled")
    rng = np.random.default_rng(20)
    for _ in range(20):
        p = np.r_[rng.uniform(-3, 3, 2), 0.0]
        R = rot_z(rng.uniform(-3, 3))
        zeta = np.r_[rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3]
        a = IdaPbcController(NOM).compute(1.3, p, R, zeta, ref)
        b = IdaPbcController(scaled).compute(1.3, p, R, zeta, ref)
        assert np.allclose(a.u_unsat, b.u_unsat, rtol=1e-9, atol=1e-9)


class _AutogradLaw(IdaPbcController):
    """The law with V_d's gradients from torch autograd of V_d itself (the oracle; the
    printed gradient then has no effect)."""

    def shaped_potential(self, kind, p_e, R_e, R_star, gains):
        return potential_autograd(kind, p_e, R_e, R_star, gains,
                                  self.params.fade_radius_m if self._fade else None)


@pytest.mark.parametrize("ref", [PoseGoal(0.5, -1.0, 2.0), CircleReference()])
def test_autograd_gradient_gives_the_same_control(ref):
    rng = np.random.default_rng(21)
    for _ in range(10):
        p = np.r_[rng.uniform(-3, 3, 2), 0.0]
        R = rot_z(rng.uniform(-3, 3)) @ exp(0.02 * rng.normal(size=3))
        zeta = rng.normal(size=6) * 0.3
        a = IdaPbcController(NOM).compute(2.0, p, R, zeta, ref)
        b = _AutogradLaw(NOM).compute(2.0, p, R, zeta, ref)
        assert np.allclose(a.u_unsat, b.u_unsat, rtol=1e-9, atol=1e-9)


def _singular_states():
    """Goal at the origin heading 0.5 rad: states on every singular set of the law."""
    psi = 0.5
    fwd = np.array([math.cos(psi), math.sin(psi), 0])
    perp = np.array([-math.sin(psi), math.cos(psi), 0])
    pts = [np.zeros(3), 1e-13 * fwd, 1e-9 * perp, -1e-7 * fwd, 0.2 * perp, -0.2 * perp,
           2.0 * fwd, -2.0 * fwd, 1e-300 * perp]
    yaws = [psi, psi + math.pi, psi - math.pi, psi + math.pi / 2, psi + 1e-12,
            psi + math.pi - 1e-12]
    for p in pts:
        for y in yaws:
            yield p, rot_z(y)
    yield 0.1 * fwd, rot_z(psi) @ exp(np.array([math.pi - 1e-9, 0, 0]))   # upside down


@pytest.mark.parametrize("variant", ["corrected", "paper"])
@pytest.mark.parametrize("potential", ["parking", "tracking"])
def test_no_nan_at_singular_states(variant, potential):
    goal = PoseGoal(0.0, 0.0, 0.5)
    c = IdaPbcController(NOM, IdaPbcParams(variant=variant, potential=potential))
    lim = c.params.input_limit
    for p, R in _singular_states():
        for zeta in (np.zeros(6), np.array([0.3, 0, 0, 0, 0, -0.2])):
            r = c.compute(0.0, p, R, zeta, goal)
            assert np.all(np.isfinite(r.u)) and np.all(np.isfinite(r.u_unsat))
            assert math.isfinite(r.H_d) and math.isfinite(r.V_d)
            # no rate limit: u is the raw law, each input clipped on its own at the limit
            # (held where |u_raw| <= lim, the limit with the raw sign where it is above)
            inside = np.abs(r.u_unsat) <= lim
            np.testing.assert_array_equal(r.u[inside], r.u_unsat[inside])
            np.testing.assert_array_equal(r.u[~inside], np.sign(r.u_unsat[~inside]) * lim)


def test_corrected_law_is_continuous_through_the_goal():
    """Crossing the goal (and its switching lines) changes u by O(distance), no kick."""
    goal = PoseGoal(0.0, 0.0, 0.5)
    c = IdaPbcController(NOM)
    rng = np.random.default_rng(22)
    for _ in range(50):
        d = np.r_[rng.normal(size=2), 0.0]
        d *= 1e-6 / np.linalg.norm(d)
        R = rot_z(rng.uniform(-3, 3))
        zeta = rng.normal(size=6) * 0.1
        a, b = c.compute(0, d, R, zeta, goal), c.compute(0, -d, R, zeta, goal)
        assert np.abs(a.u_unsat - b.u_unsat).max() < 1e-3
    paper = IdaPbcController(NOM, IdaPbcParams(variant="paper"))
    kicks = [np.abs(paper.compute(0, s * 1e-6 * np.array([0, 1.0, 0]), rot_z(1.2), np.zeros(6),
                                  goal).u_unsat).max() for s in (1, -1)]
    assert max(kicks) > 20.0   # as printed: saturating 1/rho forcing next to the goal


def test_saturation_rate_limit_and_result_fields():
    c = IdaPbcController(NOM, IdaPbcParams(input_limit=2.0, rate_limit_per_s=40.0))
    goal = PoseGoal()
    p, R, z = planar_state(-8.0, 0.0, 0.0)
    r0 = c.compute(0.0, p, R, z, goal)
    assert r0.saturated and np.all(np.abs(r0.u) == 2.0) and np.all(np.abs(r0.u_unsat) > 2.0)
    r1 = c.compute(0.05, *planar_state(-8.0, 0.0, math.pi), goal)   # facing away: u flips sign
    assert np.abs(r1.u - r0.u).max() == pytest.approx(40.0 * 0.05)
    assert r1.saturated
    assert r0.position_error_m == pytest.approx(8.0) and r0.yaw_error_rad == pytest.approx(0.0)
    assert r1.yaw_error_rad == pytest.approx(math.pi)
    assert r0.potential == "parking" and r0.model_version == "nominal"
    assert IdaPbcController(NOM).potential_kind(CircleReference()) == "tracking"
    paper = IdaPbcController(NOM, IdaPbcParams(variant="paper"))
    assert paper.potential_kind(CircleReference()) == "parking"
    with pytest.raises(ControlInputError):
        paper.potential_kind(object())


def test_matching_residual_and_H_d():
    c = IdaPbcController(NOM)
    ref = CircleReference()
    p, R, z = planar_state(0.3, -1.6, 0.4, v=0.2, omega=0.1)
    z[1] = 0.05
    r = c.compute(2.0, p, R, z, ref)
    # Only v_x and omega_z are actuated: the residual is the rest of the wrench, exactly.
    assert np.allclose(r.matching_residual[[0, 5]], 0, atol=1e-12)
    assert np.allclose(r.matching_residual[1:5], r.wrench[1:5])
    assert r.matching_residual_norm == pytest.approx(np.linalg.norm(r.wrench[1:5]))
    s = ref.sample(2.0)
    R_e = s.R.T @ R
    dz = z - np.r_[R_e.T @ s.v, R_e.T @ s.omega]
    assert r.H_d == pytest.approx(r.V_d + 0.5 * dz @ NOM.M @ dz)
    assert np.allclose(NOM.g @ r.u_unsat + r.matching_residual, r.wrench)


def test_desired_momentum_rate_is_the_time_derivative_of_the_desired_momentum():
    """d/dt (M R_e^T zeta*) along a real motion equals the "full" rate; "naive" does not."""
    ref = CircleReference()
    plant = PortHamiltonianPlant(NOM, dt=1e-4)
    p, R, z = planar_state(0.5, -1.0, 1.0, v=0.4, omega=-0.6)
    plant.reset(p[None], R[None], z[None])

    def desired(t):
        s = ref.sample(t)
        R_e = s.R.T @ plant.R[0]
        return NOM.M @ np.r_[R_e.T @ s.v, R_e.T @ s.omega]

    u, h = np.array([[2.0, -1.0]]), 1e-4
    before = desired(0.0)
    plant.step(u, 1)
    s_mid = ref.sample(h)
    R_e_mid, w_mid = s_mid.R.T @ plant.R[0], plant.zeta[0, 3:].copy()
    plant.step(u, 1)
    fd = (desired(2 * h) - before) / (2 * h)
    errs = {}
    for rate in ("full", "naive"):
        c = IdaPbcController(NOM, IdaPbcParams(momentum_rate=rate))
        errs[rate] = np.abs(c.desired_momentum_rate(w_mid, R_e_mid, s_mid, NOM.M) - fd).max()
    assert errs["full"] < 1e-5 * (1 + np.abs(fd).max())
    assert errs["naive"] > 1.0
