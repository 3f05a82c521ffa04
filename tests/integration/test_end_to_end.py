"""Every service as a process under the launcher, a short lockstep scenario, and faults."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import time

import numpy as np
import pytest
import yaml

from dlfo.apps.collect import Collector, make_plans
from dlfo.config import load_config
from dlfo.recording import mcaplog
from dlfo.runtime.bus import Bus
from dlfo.runtime.introspect import collect_status, wait_ready
from dlfo.wire import codec, topics
from dlfo.wire import messages as m
from tests.conftest import dlfo_argv, free_port, set_args, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SERVICES = ["sim_robot", "lidar_ingest", "registration", "learner", "controller"]


def _launch(tmp_path, sets, services):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    profile = {
        "router": {"listen": [endpoint]},
        "services": [{"name": "recorder", "service": "recorder", "set": [f"recorder.output={tmp_path / 'run.mcap'}"]}]
        + [{"name": s, "service": s, "restart": "on-failure", "backoff_s": 0.2} for s in services],
    }
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(profile))
    sets = [f"bus.connect=[{endpoint}]"] + sets
    proc = subprocess.Popen(dlfo_argv("launch", str(path), *set_args(sets)), stdout=open(tmp_path / "launch.log", "w"),
                            stderr=subprocess.STDOUT, start_new_session=True)
    return proc, load_config(None, sets)


def _stop_launcher(launcher) -> None:
    launcher.send_signal(signal.SIGTERM)
    try:
        launcher.wait(15)
    except subprocess.TimeoutExpired:
        os.killpg(launcher.pid, signal.SIGKILL)


def _pids(cfg) -> dict[str, int]:
    _alive, status = collect_status(cfg, 1.2)
    return {k.split("/", 1)[1]: s.pid for k, s in status.items()}


def _wait_reporting(cfg, services: set[str], timeout_s: float = 30.0) -> dict[str, int]:
    """Pids of services seen reporting over a few status windows (a busy service, such as
    a training learner, may miss one window); TimeoutError if one never reports."""
    found: dict[str, int] = {}
    wait_for(lambda: found.update(_pids(cfg)) or services <= set(found), timeout_s,
             what=f"status of {sorted(services - set(found))}")
    return found


def _controller_info(cfg) -> dict | None:
    """The controller's status ``info`` (None: it missed this status window)."""
    _alive, status = collect_status(cfg, 1.2)
    return next((s.info for k, s in status.items() if k.split("/", 1)[1] == "controller"), None)


def _pid_of(cfg, service: str, timeout_s: float = 30.0) -> int:
    return _wait_reporting(cfg, {service}, timeout_s)[service]


@pytest.mark.exclusive
@pytest.mark.timeout(400)
def test_pipeline_flows_learns_and_survives_faults(tmp_path):
    robot = "e2e" + os.urandom(3).hex()
    sets = [f"bus.robot_id={robot}", "bus.status_period_s=0.3", "sim.clock=lockstep", "lidar_ingest.lossless=true",
            "registration.lossless=true", "controller.trigger=state", "controller.autostart=false",
            "learner.retrain_every_intervals=60", "learner.online_iterations=30", "learner.threads=1",
            "learner.min_train_trajectories=1",
            f"learner.checkpoint_dir={tmp_path / 'ckpt'}", "collect.trajectories=3", "collect.steps=60",
            "collect.state_timeout_s=10"]
    launcher, cfg = _launch(tmp_path, sets, SERVICES)
    try:
        with Bus(cfg.bus, "e2e") as bus:
            seen: dict[str, int] = {}

            def count(sample):
                name = str(sample.key_expr).split("/", 2)[2]
                seen[name] = seen.get(name, 0) + 1

            bus.subscribe_raw(f"dlfo/{robot}/**", count)
            weights, ctl_status, diags, cmds = [], [], [], []
            bus.subscribe(topics.MODEL_WEIGHTS, weights.append)
            bus.subscribe(topics.CONTROLLER_STATUS, ctl_status.append)
            bus.subscribe(topics.DIAGNOSTICS, diags.append)
            bus.subscribe(topics.CMD_WHEELS, cmds.append)
            # publishers declared early, so the services have matched them before first use
            pub_ref = bus.publisher(topics.REFERENCE)
            ctl = bus.publisher(topics.CONTROLLER_COMMAND)
            wpub = bus.publisher(topics.MODEL_WEIGHTS)
            wait_for(lambda: seen.get("state/truth"), 90, what="simulator up")
            _wait_reporting(cfg, set(SERVICES), 60)

            collector = Collector(bus, cfg)
            plans = make_plans(cfg)
            collector.drive(0, plans[0])
            # registration works through its queue of scans after the drive: let it finish
            # the first trajectory (the learner needs >= 80 % of each trajectory's pairs)
            wait_for(lambda: seen.get("registration/pairs", 0) >= 0.9 * (cfg.collect.steps - 1), 60,
                     what="pairs of the first trajectory")
            # -- fault: SIGKILL registration mid-run; it is restarted and pairs resume
            before = _pid_of(cfg, "registration")
            os.kill(before, signal.SIGKILL)
            wait_for(lambda: _pids(cfg).get("registration", before) != before, 60, what="registration restarted")
            wait_ready(bus, ["registration"], 30.0)
            pairs_before = seen.get("registration/pairs", 0)
            for i, plan in enumerate(plans[1:], start=1):
                collector.drive(i, plan)
            wait_for(lambda: seen.get("registration/pairs", 0) > pairs_before + 50, 60, what="pairs after restart")
            wait_for(lambda: weights, 120, what="a pushed model")

            # -- the controller takes the push and drives with it
            pub_ref.put(m.ReferenceTrajectory(kind="pose", samples=[[0, 0, 1.0, 0]]))
            ctl.put(m.ControllerCommand(action="activate"))
            wait_for(lambda: any(s.model_version.startswith("v") for s in ctl_status), 30,
                     what="controller uses the push")
            version = [s.model_version for s in ctl_status if s.model_version.startswith("v")][-1]

            # -- fault: SIGKILL the learner; the controller keeps driving on its model
            learner_pid = _pid_of(cfg, "learner")
            n = len(cmds)
            os.kill(learner_pid, signal.SIGKILL)
            wait_for(lambda: len(cmds) > n + 60, 30, what="commands after the learner died")
            # the commands are driven by what the learner pushed (a revert would show the
            # fallback, "nominal" or an older push, and a model_reverted diagnostic)
            pushed = {f"v{w.version}" for w in weights}
            driving = {c.model_version for c in cmds[n + 20:]}
            assert version in pushed and driving <= pushed, (version, driving, sorted(pushed))
            reverts = [d.detail for d in diags if d.code == "model_reverted"]
            assert not reverts, reverts
            info = wait_for(lambda: _controller_info(cfg), 15, what="controller status")
            assert info["reverted_from"] == "" and info["model_version"] in pushed, info

            # -- fault: a corrupted weights message is refused
            blob = np.frombuffer(b"\x00" * 512, np.uint8)
            wpub.put(m.ModelWeights(version=999, sha256=hashlib.sha256(b"other").hexdigest(), architecture="x",
                                    blob=blob))
            wait_for(lambda: any(d.code == "model_refused" and d.source == "controller" for d in diags), 20,
                     what="corrupted weights refused")

            # -- fault: garbage bytes on every topic; every service keeps running
            for name in topics.ALL_TOPICS:
                for payload in (b"", b"\xff" * 13, b"DLFO" + os.urandom(64)):
                    bus.session.put(f"dlfo/{robot}/{name}", payload)
            n = len(cmds)
            wait_for(lambda: len(cmds) > n + 40, 30, what="the loop still running after garbage")
            time.sleep(1.0)
            # every service still reports (a crashed one never would)
            _wait_reporting(cfg, {"sim_robot", "lidar_ingest", "registration", "controller", "recorder"}, 15)
            assert any(d.code == "decode_error" for d in diags)
    finally:
        _stop_launcher(launcher)
    # -- the recording holds every topic that flowed, and it replays
    recorded = {k.split("/", 2)[2] for k in mcaplog.summary(tmp_path / "run.mcap") if k.startswith("dlfo/")}
    expected = {"lidar/points", "lidar/scan", "registration/pairs", "cmd/wheels", "state/truth", "state/lidar_odom",
                "wheels/odom", "model/weights", "diagnostics", "reference/trajectory", "controller/status",
                "sim/command", "sim/clock", "collect/events", "controller/command"}
    assert expected <= recorded, expected - recorded
    events, garbage = [], 0
    for s in mcaplog.iter_samples(tmp_path / "run.mcap"):
        if s.key.endswith("collect/events"):
            try:
                events.append(codec.decode(s.payload))
            except codec.DecodeError:
                garbage += 1  # the garbage sent above is recorded too: nothing received is lost
    assert len(events) == 6 and garbage == 3


@pytest.mark.timeout(120)
def test_watchdog_stops_the_robot_when_the_controller_dies(tmp_path):
    robot = "wd" + os.urandom(3).hex()
    sets = [f"bus.robot_id={robot}", "sim.world=empty", "controller.reference.kind=pose",
            "controller.reference.goal=[8.0, 0.0, 0.0]", "sim.watchdog_s=0.25"]
    launcher, cfg = _launch(tmp_path, sets, ["sim_robot", "controller"])
    try:
        with Bus(cfg.bus, "watch") as bus:
            states, diags = [], []
            bus.subscribe(topics.STATE_TRUTH, states.append)
            bus.subscribe(topics.DIAGNOSTICS, diags.append)
            wait_for(lambda: states and np.linalg.norm(states[-1].linear_velocity) > 0.3, 60, what="robot driving")
            wait_for(lambda: "controller" in _pids(cfg), 20, what="controller status")
            ctl_pid = _pid_of(cfg, "controller")
            # stop the launcher from restarting it, then kill it
            os.kill(ctl_pid, signal.SIGSTOP)
            wait_for(lambda: any(d.code == "watchdog" for d in diags), 10, what="watchdog diagnostic")
            time.sleep(2.0)
            speed = np.linalg.norm(states[-1].linear_velocity)
            os.kill(ctl_pid, signal.SIGKILL)
    finally:
        _stop_launcher(launcher)
    assert speed < 0.05
