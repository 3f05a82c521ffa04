"""Processes that only talk on the bus (recorder, teleop, ``dlfo status``) load neither
MuJoCo nor torch: importing the configuration tree and the bus must not pull them in (nor
Open3D or SciPy: the registration parameters live in ``dlfo.registration.params``)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.timeout(60)
# the learner service trains in a worker process: the service process itself stays light
@pytest.mark.parametrize("modules", [["dlfo.config", "dlfo.runtime.bus"], ["dlfo_services.learner.main"]])
def test_config_and_bus_load_no_mujoco_and_no_torch(modules):
    code = ("import json, sys\n" + "".join(f"import {m}\n" for m in modules)
            + "print(json.dumps({k: k in sys.modules for k in ('mujoco', 'torch')}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert not any(loaded.values()), f"importing {modules} loads {[k for k, v in loaded.items() if v]}"


def _loaded_after_import(modules: list[str], heavy: tuple[str, ...]) -> list[str]:
    code = ("import json, sys\n" + "".join(f"import {m}\n" for m in modules)
            + f"print(json.dumps([k for k in {heavy!r} if k in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.timeout(60)
def test_config_and_bus_load_no_numerical_stack():
    heavy = ("mujoco", "torch", "open3d", "scipy")
    assert _loaded_after_import(["dlfo.config", "dlfo.runtime.bus"], heavy) == []
    # the factories that build the cores from the tree are a separate module
    assert "dlfo.config.factories" not in _loaded_after_import(["dlfo.config"], ("dlfo.config.factories",))


def test_the_registration_names_still_resolve_on_first_use():
    import dlfo.registration
    from dlfo.registration import methods, params, registrar

    assert dlfo.registration.Registrar is registrar.Registrar
    assert dlfo.registration.RegistrationParams is methods.RegistrationParams is params.RegistrationParams
    assert dlfo.registration.sample_correspondences.__name__ == "sample_correspondences"
    with pytest.raises(AttributeError, match="no attribute"):
        dlfo.registration.NoSuchThing  # noqa: B018


def test_the_simulator_names_still_resolve_on_first_use():
    import dlfo.sim

    assert dlfo.sim.SimRobot.__name__ == "SimRobot" and "room" in dlfo.sim.WORLDS
    with pytest.raises(AttributeError, match="no attribute"):
        dlfo.sim.NoSuchThing  # noqa: B018


@pytest.mark.timeout(60)
def test_the_model_package_loads_no_torch_until_a_name_is_used():
    assert _loaded_after_import(["dlfo.model"], ("torch",)) == []
    # the data set container is numpy only: the learner service builds data sets without torch
    assert _loaded_after_import(["dlfo.model.data"], ("torch",)) == []
    assert _loaded_after_import(["dlfo.learning.dataset"], ("torch",)) == []
    code = "import sys\nfrom dlfo.model import PortHamiltonianSE3\nprint('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50, check=True)
    assert out.stdout.strip().splitlines()[-1] == "True"  # the names resolve on first use


def test_the_model_names_still_resolve_on_first_use():
    import dlfo.model
    from dlfo.model import checkpoint, hamiltonian

    assert dlfo.model.PortHamiltonianSE3 is hamiltonian.PortHamiltonianSE3
    assert dlfo.model.load_weights is checkpoint.load_weights
    assert all(getattr(dlfo.model, name) is not None for name in dlfo.model.__all__)
    with pytest.raises(AttributeError, match="no attribute"):
        dlfo.model.NoSuchThing  # noqa: B018
