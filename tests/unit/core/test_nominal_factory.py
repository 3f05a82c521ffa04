"""One nominal model: the controller's ``nominal``, the learner's start and the guard's
fallback are the same M, D and g, in the configured input mode."""

from __future__ import annotations

import ast

import numpy as np
import pytest

from dlfo.config import load_config
from dlfo.config.factories import build_model, named_control_model, nominal_control_model, nominal_params
from dlfo.model.adapter import HamiltonianAdapter
from dlfo.physics.nominal import make_nominal
from tests.conftest import REPO


@pytest.mark.parametrize("mode", ["torque", "velocity"])
def test_the_controllers_nominal_is_the_learners_start_in_the_input_mode(mode):
    cfg = load_config(None, [f"sim.input.mode={mode}"])
    controller = named_control_model("nominal", cfg)
    assert controller.version == "nominal"
    M, D, g = nominal_params(cfg).arrays()
    np.testing.assert_array_equal(controller.M, M)
    np.testing.assert_array_equal(controller.D, D)
    np.testing.assert_array_equal(controller.g, g)
    # the untrained learned model (nominal + zero residual) has the same terms, as the
    # controller evaluates a learned model
    terms = HamiltonianAdapter(build_model(cfg)).terms(np.zeros(3), np.eye(3), np.zeros(6))
    np.testing.assert_allclose(terms.M, M, rtol=1e-6, atol=1e-9)  # the learner computes in float32
    np.testing.assert_allclose(terms.D, D, rtol=1e-6, atol=1e-9)  # the learner computes in float32
    np.testing.assert_allclose(terms.g, g, rtol=1e-6, atol=1e-9)  # the learner computes in float32


def test_a_wheel_speed_robots_nominal_has_the_velocity_input_map():
    torque = nominal_control_model(load_config(None, ["sim.input.mode=torque"]))
    velocity = nominal_control_model(load_config(None, ["sim.input.mode=velocity"]))
    ratio = velocity.g[np.abs(torque.g) > 0] / torque.g[np.abs(torque.g) > 0]
    expected = make_nominal(input_mode="velocity").arrays()[2][0, 0] / make_nominal().arrays()[2][0, 0]
    np.testing.assert_allclose(ratio, expected)
    assert expected != 1.0
    np.testing.assert_array_equal(velocity.M, torque.M)


def _calls(name: str) -> list[str]:
    """Where the package sources call ``name(`` (file:line), tests left out."""
    found = []
    for path in [*(REPO / "shared").rglob("*.py"), *(REPO / "services").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call):
                f = node.func
                called = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                if called == name:
                    found.append(f"{path.relative_to(REPO)}:{node.lineno}")
    return found


def test_the_nominal_model_is_built_in_one_place():
    """Services and apps take the nominal from the config factories; only the factories, the
    cores' own defaults and the benchmarks (which measure the default robot) call the core
    constructors."""
    core = ("shared/dlfo/config/factories.py", "shared/dlfo/control/models.py", "shared/dlfo/physics/nominal.py",
            "shared/dlfo/model/synthetic.py", "shared/dlfo/model/bench.py", "shared/dlfo/control/bench.py",
            "shared/dlfo/apps/bench_system.py")
    for name in ("make_nominal", "jackal_torque_model"):
        assert [c for c in _calls(name) if not c.startswith(core)] == [], name
    # the constant nominal: the config factory's, called with the config, everywhere else
    direct = [c for c in _calls("nominal_control_model") if not c.startswith(core)]
    assert direct and all(_line(c).count("factories.nominal_control_model(") == 1 for c in direct), direct


def _line(where: str) -> str:
    path, line = where.rsplit(":", 1)
    return (REPO / path).read_text().splitlines()[int(line) - 1]
