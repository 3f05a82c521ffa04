"""Processes that only talk on the bus (recorder, teleop, ``dlfo status``) load neither
MuJoCo nor torch: importing the configuration tree and the bus must not pull them in."""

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


def test_the_simulator_names_still_resolve_on_first_use():
    import dlfo.sim

    assert dlfo.sim.SimRobot.__name__ == "SimRobot" and "room" in dlfo.sim.WORLDS
    with pytest.raises(AttributeError, match="no attribute"):
        dlfo.sim.NoSuchThing  # noqa: B018
