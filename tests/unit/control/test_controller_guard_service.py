"""The controller service's guarded hot-swap, in process: a stand-in bus, the batched
port-Hamiltonian plant as the robot, one tick per state (as with the lockstep simulator)."""

from __future__ import annotations

import hashlib

import numpy as np
import torch  # noqa: E402

from dlfo.config import load_config  # noqa: E402
from dlfo.control.models import nominal_control_model  # noqa: E402
from dlfo.control.plant import PortHamiltonianPlant  # noqa: E402
from dlfo.control.references import CircleReference  # noqa: E402
from dlfo.geometry import matrix_to_quat  # noqa: E402
from dlfo.wire import messages as m  # noqa: E402
from dlfo.wire import topics  # noqa: E402
from dlfo_services.controller.main import ControllerService  # noqa: E402

DT = 0.05


class _Pub:
    def __init__(self, bus, name):
        self.bus, self.name = bus, name

    def put(self, msg):
        self.bus.out.setdefault(self.name, []).append(msg)


class _Bus:
    """What the controller uses of :class:`dlfo.runtime.bus.Bus`, recording everything."""

    def __init__(self):
        self.out, self.subs, self.info, self.diags, self.counters = {}, {}, {}, [], {}

    def publisher(self, topic, **_kw):
        return _Pub(self, topic.name)

    def subscribe(self, topic, cb, **_kw):
        self.subs[topic.name] = cb

    def diagnostic(self, code, detail, *, key="", level="warn"):
        self.diags.append((code, key, detail))

    def count(self, name, n=1):
        self.counters[name] = self.counters.get(name, 0) + n


def weights(version: int, negate_gain: bool = False) -> m.ModelWeights:
    """The untrained learned model (equal to the nominal), optionally with g -> -g (passes
    every check of the weights themselves: finite, stable, finite terms)."""
    from dlfo.model import PortHamiltonianSE3, fingerprint, make_nominal, save_weights

    model = PortHamiltonianSE3(make_nominal())
    if negate_gain:
        with torch.no_grad():  # g = g_bar + raw * row scale on rows v_x, w_z: raw = -2 sign(g_bar)
            model.gain_term.raw.copy_(-2.0 * torch.sign(model.gain_term.nominal[[0, 5]]).reshape(-1))
        assert torch.allclose(model.gain(), -model.gain_term.nominal)
    blob = save_weights(model)
    return m.ModelWeights(version=version, sha256=hashlib.sha256(blob).hexdigest(), architecture=fingerprint(model),
                          blob=np.frombuffer(blob, np.uint8))


class Loop:
    """Controller + plant, circle tracking from the circle's start."""

    def __init__(self, *sets: str):
        self.bus = _Bus()
        cfg = load_config(None, ["controller.trigger=state", "controller.model=latest", *sets])
        self.ctl = ControllerService(self.bus, cfg)
        self.ref = CircleReference(radius_m=2.0, period_s=20.0)
        self.plant = PortHamiltonianPlant(nominal_control_model(), dt=DT / 10)
        s0 = self.ref.sample(0.0)
        self.plant.reset(s0.p[None], s0.R[None], np.zeros((1, 6)))
        self.t = 0.0
        self.errors: list[float] = []
        self.send(topics.REFERENCE, m.ReferenceTrajectory(kind="circle", samples=np.zeros((0, 4)),
                                                          params={"radius_m": 2.0, "period_s": 20.0}))

    def send(self, topic, msg):
        self.bus.subs[topic.name](msg)

    def state(self):
        z = self.plant.zeta[0]
        return m.RobotState(stamp_ns=int(round(self.t * 1e9)), position=self.plant.p[0],
                            orientation=matrix_to_quat(self.plant.R[0]), linear_velocity=z[:3], angular_velocity=z[3:])

    def run(self, steps: int) -> None:
        for _ in range(steps):
            n = len(self.cmds)
            self.send(self.ctl.state_topic, self.state())
            u = np.array([self.cmds[-1].left, self.cmds[-1].right]) if len(self.cmds) > n else np.zeros(2)
            self.plant.step(u[None], 10)
            self.t += DT
            self.errors.append(float(np.linalg.norm(self.plant.p[0, :2] - self.ref.sample(self.t).p[:2])))

    @property
    def cmds(self):
        return self.bus.out.setdefault(topics.CMD_WHEELS.name, [])

    def codes(self, code):
        return [d for d in self.bus.diags if d[0] == code]


def test_good_push_is_taken_and_a_sign_inverted_one_refused_before_it_drives():
    loop = Loop()
    loop.run(60)
    loop.send(topics.MODEL_WEIGHTS, weights(1))
    loop.run(2)
    assert loop.ctl.version == "v1" and loop.bus.info["model_accepted"] == "v1"
    loop.send(topics.MODEL_WEIGHTS, weights(2, negate_gain=True))
    (code, key, detail), = loop.codes("model_refused")
    assert "v2" in key and "weights v2 not taken" in detail and "v1 kept" in detail
    assert loop.bus.info["model_refused"] == "v2"
    loop.run(60)
    assert {c.model_version for c in loop.cmds} == {"nominal", "v1"}
    assert max(loop.errors) < 0.1
    loop.send(topics.MODEL_WEIGHTS, weights(2))  # the same version again: never taken
    assert "not newer" in loop.codes("model_not_newer")[0][2]


def test_model_taken_while_inactive_is_judged_at_activation_and_never_taken_again():
    loop = Loop()
    loop.run(60)
    loop.send(topics.MODEL_WEIGHTS, weights(1))
    loop.run(20)
    loop.send(topics.CONTROLLER_COMMAND, m.ControllerCommand(action="deactivate"))
    loop.send(topics.MODEL_WEIGHTS, weights(3, negate_gain=True))
    assert loop.bus.info["model_accepted"] == "v3"  # nothing drives: taken at once
    n = len(loop.cmds)
    loop.send(topics.CONTROLLER_COMMAND, m.ControllerCommand(action="activate"))
    loop.run(40)
    assert {c.model_version for c in loop.cmds[n:]} == {"v1"}  # v3 never commanded
    (code, key, detail), = loop.codes("model_reverted")
    assert "v3" in key and detail.startswith("model v3 reverted to v1")
    assert loop.bus.info["reverted_from"] == "v3"
    loop.send(topics.CONTROLLER_COMMAND, m.ControllerCommand(action="select_model", model="latest"))
    loop.run(2)
    assert loop.ctl.version == "v1"


def test_model_taken_with_no_live_data_is_reverted_within_a_few_ticks():
    loop = Loop("controller.autostart=false")
    loop.send(topics.MODEL_WEIGHTS, weights(1, negate_gain=True))
    loop.send(topics.CONTROLLER_COMMAND, m.ControllerCommand(action="activate"))
    loop.run(60)
    versions = [c.model_version for c in loop.cmds]
    assert 0 < versions.count("v1") <= 4 and versions[-1] == "nominal"
    assert loop.codes("model_reverted")
    assert max(loop.errors) < 0.3


def test_tracking_bound_reverts_what_the_predictions_let_through():
    loop = Loop("controller.guard.tolerance=1000", "controller.guard.max_prediction_error_m=100")
    loop.run(60)
    loop.send(topics.MODEL_WEIGHTS, weights(1, negate_gain=True))
    loop.run(40)
    (code, key, detail), = loop.codes("model_reverted")
    assert "position error" in detail and "v1" in key
    assert loop.ctl.version == "nominal"
    assert max(loop.errors) < 0.5


def test_without_the_guard_every_verified_push_is_taken():
    loop = Loop("controller.guard.enabled=false")
    loop.run(30)
    loop.send(topics.MODEL_WEIGHTS, weights(1, negate_gain=True))
    loop.run(2)
    assert loop.ctl.version == "v1" and not loop.codes("model_refused")
