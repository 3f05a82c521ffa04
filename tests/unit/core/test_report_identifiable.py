"""Identifiable quantities (M^-1 g, diag M^-1 D) of learned, nominal and true models, and
the report's table and plot of them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dlfo.apps.demo import identifiable
from dlfo.apps.report import write_report
from dlfo.config import load_config
from dlfo.config.factories import build_model, sim_params
from dlfo.model import ModelOptions, PortHamiltonianSE3, make_nominal, save_weights
from dlfo.model.identify import QUANTITIES, compare, model_quantities, planar_quantities, relative_errors
from dlfo.physics.params import (
    JACKAL_CONSTRAINT_DAMPING_NSPM,
    JACKAL_INERTIA_KGM2,
    JACKAL_MASS_KG,
    JACKAL_TRACK_M,
    JACKAL_WHEEL_DAMPING_NMS,
    JACKAL_WHEEL_RADIUS_M,
)
from dlfo.sim.params import mass_properties
from dlfo.sim.truth import TrueDiffDriveModel


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def nominal_by_hand() -> dict[str, float]:
    r, w, m, J = JACKAL_WHEEL_RADIUS_M, JACKAL_TRACK_M, JACKAL_MASS_KG, JACKAL_INERTIA_KGM2
    b = JACKAL_WHEEL_DAMPING_NMS
    return {"Minv_g_vx_left": 1 / (r * m), "Minv_g_vx_right": 1 / (r * m),
            "Minv_g_wz_left": -w / (2 * r) / J, "Minv_g_wz_right": w / (2 * r) / J,
            "Minv_D_vx": 2 * b / r**2 / m, "Minv_D_vy": JACKAL_CONSTRAINT_DAMPING_NSPM / m,
            "Minv_D_wz": 2 * b * (w / 2) ** 2 / r**2 / J}


def truth_by_hand(cfg) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Torque mode, no slip: a wheel torque tau pushes tau / r on m_eff = m + 2 J_w / r^2 and
    turns with tau w / (2 r) on I_eff = I_zz + J_w w^2 / (2 r^2); wheel damping b likewise."""
    p = sim_params(cfg)
    wh = p.robot.wheels
    r, w, jw, b = wh.radius_m, wh.track_m, wh.axial_inertia(), wh.damping
    mass, com, inertia = mass_properties(p)
    assert abs(com[1]) < 1e-12  # no v_x / omega_z coupling through a sideways centre of mass
    m_eff = mass + 2 * jw / r**2
    i_eff = inertia[2, 2] + jw * w**2 / (2 * r**2)
    return {"Minv_g_vx_left": 1 / (r * m_eff), "Minv_g_vx_right": 1 / (r * m_eff),
            "Minv_g_wz_left": -w / (2 * r) / i_eff, "Minv_g_wz_right": w / (2 * r) / i_eff,
            "Minv_D_vx": 2 * b / r**2 / m_eff, "Minv_D_vy": 0.0, "Minv_D_wz": b * w**2 / (2 * r**2) / i_eff}


def test_nominal_model_by_hand() -> None:
    got = model_quantities(build_model(load_config(None, [])))
    want = nominal_by_hand()
    assert set(got) == set(QUANTITIES)
    for k in QUANTITIES:
        assert got[k] == pytest.approx(want[k], rel=1e-5), k


@pytest.mark.parametrize("sets", [[], ["sim.nominal=true"]])
def test_true_robot_by_hand(sets: list[str]) -> None:
    cfg = load_config(None, sets)
    true = TrueDiffDriveModel(sim_params(cfg))
    got, want = planar_quantities(true.M, true.D, true.g), truth_by_hand(cfg)
    for k in QUANTITIES:
        assert got[k] == pytest.approx(want[k], rel=1e-12, abs=1e-15), k


def test_default_true_forward_gain_number() -> None:
    # 22 kg robot, r = 0.098 m, wheels of 1.25 kg... as configured: m_eff = 24.34 kg
    got = planar_quantities(*(lambda t: (t.M, t.D, t.g))(TrueDiffDriveModel(sim_params(load_config(None, [])))))
    assert got["Minv_g_vx_left"] == pytest.approx(0.4192, abs=1e-4)
    assert got["Minv_D_vy"] == 0.0


def test_gauge_free() -> None:
    true = TrueDiffDriveModel(sim_params(load_config(None, [])))
    a = planar_quantities(true.M, true.D, true.g)
    b = planar_quantities(3.0 * true.M, 3.0 * true.D, 3.0 * true.g)
    for k in QUANTITIES:
        assert b[k] == pytest.approx(a[k], rel=1e-12)
    nominal = make_nominal()
    model = PortHamiltonianSE3(nominal)
    M, D, g = nominal.arrays()
    # the nominal's M is diagonal: the planar reduction and the free-body inverse agree
    plain = planar_quantities(M, D, g)
    for k, v in model_quantities(model).items():
        assert v == pytest.approx(plain[k], rel=1e-5), k


def test_learned_equal_to_nominal_has_the_nominal_error() -> None:
    cfg = load_config(None, [])
    nom = model_quantities(build_model(cfg))
    truth = truth_by_hand(cfg)
    out = compare({"learned": dict(nom), "nominal": nom}, truth)
    assert out["rel_err"]["learned"] == out["rel_err"]["nominal"]
    err = out["rel_err"]["nominal"]
    assert err["Minv_D_vy"] is None  # true value zero
    assert err["Minv_g_vx_left"] == pytest.approx(nom["Minv_g_vx_left"] / truth["Minv_g_vx_left"] - 1.0)
    # 16 kg nominal against a 24.3 kg effective mass: the nominal overestimates the gain
    assert err["Minv_g_vx_left"] == pytest.approx(24.3412 / 16.0 - 1.0, abs=1e-3)
    assert err["Minv_g_wz_left"] == pytest.approx(err["Minv_g_wz_right"])


def test_relative_error_sign_and_zero() -> None:
    e = relative_errors({"Minv_g_wz_left": -2.0, "Minv_g_vx_left": 3.0, "Minv_D_vy": 5.0},
                        {"Minv_g_wz_left": -4.0, "Minv_g_vx_left": 2.0, "Minv_D_vy": 0.0})
    assert e == {"Minv_g_wz_left": -0.5, "Minv_g_vx_left": 0.5, "Minv_D_vy": None}


def test_state_dependent_model_at_rest() -> None:
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(mass="state", damping="state", gain="state"),
                               dtype=torch.float64)
    got = model_quantities(model)
    for k, v in nominal_by_hand().items():
        assert got[k] == pytest.approx(v, rel=1e-9), k


def test_demo_identifiable_and_report(tmp_path: Path) -> None:
    cfg = load_config(None, [])
    learned = build_model(cfg)
    with torch.no_grad():
        learned.gain_term.raw[:] = torch.tensor([-0.3, -0.3, 0.0, 0.0])  # forward gain 30 % lower
    (tmp_path / "model.safetensors").write_bytes(save_weights(learned))
    ident = identifiable(cfg, tmp_path / "model.safetensors")
    assert set(ident) >= {"learned", "nominal", "true", "rel_err", "evaluated_at"}
    assert ident["learned"]["Minv_g_vx_left"] == pytest.approx(0.7 * ident["nominal"]["Minv_g_vx_left"], rel=1e-5)
    assert ident["learned"]["Minv_g_wz_right"] == pytest.approx(ident["nominal"]["Minv_g_wz_right"], rel=1e-5)
    assert abs(ident["rel_err"]["learned"]["Minv_g_vx_left"]) < abs(ident["rel_err"]["nominal"]["Minv_g_vx_left"])

    report = {"identifiable": ident, "checks": {}, "wall_s": {}}
    write_report(tmp_path, report)
    assert (tmp_path / "identifiable.png").stat().st_size > 1000
    md = (tmp_path / "report.md").read_text()
    assert "## Identifiable quantities" in md and "| Minv_g_vx_left |" in md
    assert "identifiable.png" in md
    saved = json.loads((tmp_path / "report.json").read_text())
    assert np.isclose(saved["identifiable"]["true"]["Minv_g_vx_left"], ident["true"]["Minv_g_vx_left"])


def test_no_learned_model_still_compares_nominal(tmp_path: Path) -> None:
    ident = identifiable(load_config(None, []), tmp_path / "missing.safetensors")
    assert "learned" not in ident and set(ident["rel_err"]) == {"nominal"}
