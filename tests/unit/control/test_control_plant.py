"""The RK4 port-Hamiltonian plant against exact answers."""

import numpy as np
import pytest

from dlfo.control.models import ConstantModel, nominal_control_model
from dlfo.control.plant import PortHamiltonianPlant, planar_state
from dlfo.control.so3 import exp


def _random_states(B, seed):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(B, 3))
    R = np.stack([exp(w) for w in rng.normal(size=(B, 3))])
    zeta = rng.normal(size=(B, 6))
    return p, R, zeta


def test_energy_conserved_without_damping_and_input():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    M = A @ A.T + 2 * np.eye(6)
    g = np.zeros((6, 2))
    g[0, 0] = g[5, 1] = 1.0
    plant = PortHamiltonianPlant(ConstantModel(M, np.zeros((6, 6)), g), dt=1e-3)
    plant.reset(*_random_states(3, 5))
    E0 = plant.energy()
    plant.step(np.zeros((3, 2)), 2000)
    assert np.allclose(plant.energy(), E0, rtol=1e-9)
    R = plant.R
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-10)


def test_power_balance_with_damping_and_input():
    """dH/dt = -zeta^T D zeta + zeta^T g u (passivity), integrated over 0.2 s."""
    m = nominal_control_model()
    plant = PortHamiltonianPlant(m, dt=1e-4)
    plant.reset(*_random_states(2, 6))
    u = np.array([[3.0, -1.0], [0.5, 2.0]])
    E0, work = plant.energy(), np.zeros(2)
    for _ in range(2000):
        z0 = plant.zeta
        plant.step(u, 1)
        zm = 0.5 * (z0 + plant.zeta)
        power_in = np.einsum("bi,bi->b", zm, u @ m.g.T)
        work += 1e-4 * (power_in - np.einsum("bi,ij,bj->b", zm, m.D, zm))
    assert np.allclose(plant.energy() - E0, work, rtol=1e-5, atol=1e-6)


def test_straight_line_constant_torque():
    """Equal torques from rest: v_x(t) = F/D_x (1 - exp(-D_x t/m)), no turning."""
    m = nominal_control_model()
    plant = PortHamiltonianPlant(m)
    plant.reset(*(np.stack([a]) for a in planar_state(0, 0, 0)))
    plant.step(np.array([[1.0, 1.0]]), 1000)
    F, Dx = 2 / 0.098, m.D[0, 0]
    assert plant.zeta[0, 0] == pytest.approx(F / Dx * (1 - np.exp(-Dx / 16.0)), rel=1e-9)
    assert abs(plant.zeta[0, 5]) < 1e-15 and abs(plant.p[0, 1]) < 1e-15
