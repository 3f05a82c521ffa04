"""The online learner trains on exactly the recorded data: it is ready only once it is
subscribed, drivers wait for that, every input reaches it through the recoverable journal
class, and training runs in a worker process that never starves the service."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import yaml

from dlfo.apps.collect import collect
from dlfo.config import load_config
from dlfo.learning.dataset import Recording, build_trajectories
from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import dlfo_argv, free_port, set_args, stop_process, wait_endpoint, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PIPELINE = ["sim.clock=lockstep", "lidar_ingest.lossless=true", "registration.lossless=true"]

#: A learner whose start-up (the checkpoint load) takes 8 s: long enough that a driver
#: that does not wait for readiness loses its first trajectories.
SLOW_LEARNER = """
import sys, time
from dlfo_services.learner import main as learner
slow = learner.Learner._resume
learner.Learner._resume = lambda self: (time.sleep(8.0), slow(self))[1]
from dlfo.apps.cli import main
sys.exit(main(["run", "learner", *sys.argv[1:]]))
"""


def _rounds(ckpt: Path) -> list[Path]:
    return sorted((ckpt / "datasets").glob("round_*.npz"))


def _trajectories(path: Path, cfg):
    return build_trajectories(Recording.from_mcap([path]), dt=0.05, m_corr=cfg.learner.correspondences)


def _newest_round_equals(ckpt: Path, expected: dict[str, np.ndarray]) -> bool:
    rounds = _rounds(ckpt)
    if not rounds:
        return False
    try:
        with np.load(rounds[-1]) as dumped:
            for name, arr in expected.items():
                np.testing.assert_array_equal(dumped[name], arr)  # NaN equals NaN here
    except (OSError, ValueError, EOFError, KeyError, AssertionError):  # still being written, or a later
        return False  # round will hold the rest
    return True


def _start(argv):
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


@pytest.mark.timeout(300)
def test_learner_dataset_equals_the_recording_despite_a_slow_start(tmp_path, bus_sets):
    """Under the launcher: the learner's data set of its last round equals
    ``build_trajectories`` of the recorder's MCAP (and of collect's own), array for array.

    Registration can fall behind the lockstep collection and pause for longer than the
    learner's settle time, so a first round may start before the last pairs are in; the
    round after them must then hold everything (a pair the learner lost never comes)."""
    ckpt = tmp_path / "ckpt"
    sets = [s for s in bus_sets if not s.startswith("bus.connect")] + PIPELINE + [
        "collect.trajectories=4", "collect.steps=40", "collect.state_timeout_s=5",
        "learner.min_train_trajectories=2", "learner.held_out=2",
        "learner.iterations=3", "learner.online_iterations=3", "learner.retrain_every_intervals=100000",
        "learner.dump_datasets=true", f"learner.checkpoint_dir={ckpt}"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sets.append(f"bus.connect=[{endpoint}]")
    profile = {"router": {"listen": [endpoint]}, "services": [
        {"name": "recorder", "service": "recorder", "set": [f"recorder.output={tmp_path / 'run.mcap'}"]},
        *({"name": n, "service": n} for n in ("sim_robot", "lidar_ingest", "registration")),
        {"name": "learner", "command": [sys.executable, "-c", SLOW_LEARNER, *set_args(sets)]}]}
    (tmp_path / "profile.yaml").write_text(yaml.safe_dump(profile))
    launcher = _start(dlfo_argv("launch", str(tmp_path / "profile.yaml"), *set_args(sets)))
    try:
        cfg = load_config(None, sets)
        wait_endpoint(endpoint, 20)
        with Bus(cfg.bus, "watch", status=False) as bus:
            statuses: list[m.ServiceStatus] = []
            bus.subscribe(topics.status_topic("learner"), statuses.append)
            wait_for(lambda: statuses, 40, what="the learner alive")
            t0 = time.monotonic()
            # alive but not ready while it loads: a driver must wait
            assert not statuses[0].ready
            collect(cfg, tmp_path / "collect.mcap")  # drives at once; waits for readiness itself
            assert any(s.ready for s in statuses), [(s.ready, s.state) for s in statuses][-5:]
            assert time.monotonic() - t0 >= 5.0
            expected = _trajectories(tmp_path / "collect.mcap", cfg).arrays()  # complete once collect returns
            wait_for(lambda: _newest_round_equals(ckpt, expected), 120, period_s=0.5,
                     what="a learner round on all the collected data")
            wait_for(lambda: "worker_rss_mb" in statuses[-1].info, 60, what="the worker's memory after a round")
            info = statuses[-1].info
            # torch lives in the worker only: nothing the service received from it loaded torch there
            service_maps = Path(f"/proc/{statuses[-1].pid}/maps").read_text()
    finally:
        stop_process(launcher, timeout_s=10)  # the recorder closes its file
    # the worker's memory at rest (torch loaded) and the round's peak, which is no less
    assert 100.0 < info["worker_rss_mb"] <= info["worker_round_peak_mb"], info
    assert info["worker_pid"] != launcher.pid
    assert "libtorch" not in service_maps
    learner = np.load(_rounds(ckpt)[-1])
    for path in (tmp_path / "run.mcap", tmp_path / "collect.mcap"):
        ts = _trajectories(path, cfg)
        assert ts.info["input_source"] == "robot/applied"
        assert ts.u_mask.all() and ts.u.shape[0] == 4
        assert np.abs(ts.u).max() > 0.1  # the commands that were driven, not zeros
        for name, arr in ts.arrays().items():
            np.testing.assert_array_equal(learner[name], arr, err_msg=f"{name} differs from {path.name}")
        assert set(learner.files) == set(ts.arrays())  # states included: simulation truth


def write_synthetic_snapshot(cfg, path, n_traj: int = 3, steps: int = 20, dt: float = 0.05):
    """A learner window holding ``n_traj`` synthetic trajectories (:func:`_synthetic_trajectories`),
    written to ``path`` as a round's snapshot; returns their (events, applied, pairs)."""
    from dlfo_services.learner.window import OnlineDataset

    events, applied, pairs = _synthetic_trajectories(n_traj, steps, cfg.learner.correspondences, dt)
    data = OnlineDataset(max_trajectories=8)
    for e in events:
        data.add_event(e)
    for a, p in zip(applied, pairs, strict=True):
        data.add_applied(a)
        data.add_pair(p)
    data.snapshot().write(path)
    return events, applied, pairs


def _synthetic_trajectories(n_traj: int, steps: int, m_corr: int, dt: float):
    """(events, applied, pairs) of a known system, stamped on a lockstep-like clock."""
    from dlfo.geometry import matrix_to_quat
    from dlfo.model.synthetic import make_dataset

    data = make_dataset(n_traj=n_traj, n_steps=steps, n_points=m_corr, dt=dt, seed=0)
    events, applied, pairs = [], [], []
    step_ns = int(dt * 1e9)
    t = 10**9
    for d in range(n_traj):
        X = data.states[d]  # float64

        def state(k, stamp, X=X):
            R = X[k, 3:12].reshape(3, 3)
            return m.RobotState(stamp_ns=stamp, position=X[k, :3], orientation=matrix_to_quat(R),
                                linear_velocity=X[k, 12:15], angular_velocity=X[k, 15:18])

        events.append(m.TrajectoryEvent(stamp_ns=t, event="start", index=d, steps=steps, dt_s=dt,
                                        initial_state=state(0, t)))
        for k in range(steps):
            tk = t + k * step_ns
            u = data.u[d, k]
            applied.append(m.AppliedInput(stamp_ns=tk, left=float(u[0]), right=float(u[1]), dt_s=dt,
                                          state_after=state(k + 1, tk + step_ns)))
            pairs.append(m.Correspondences(stamp_ns=tk + step_ns, src=data.src[d, k].astype("<f4"),
                                           dst=data.dst[d, k].astype("<f4"), requested=m_corr,
                                           scan_stamps_ns=(tk, tk + step_ns)))
        t += steps * step_ns
        events.append(m.TrajectoryEvent(stamp_ns=t, event="end", index=d, steps=steps, dt_s=dt))
        t += 10 * step_ns
    return events, applied, pairs


@pytest.mark.timeout(240)
def test_training_in_a_worker_loses_no_input_and_no_status_window(tmp_path, bus_sets):
    sets = bus_sets + ["learner.min_train_trajectories=2", "learner.held_out=2", "learner.iterations=400",
                       "learner.threads=2", "learner.retrain_every_intervals=100000",
                       f"learner.checkpoint_dir={tmp_path / 'ckpt'}"]
    cfg = load_config(None, sets)
    log_path = tmp_path / "learner.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen(dlfo_argv("run", "learner", *set_args(sets)), stdout=log_file,
                                stderr=subprocess.STDOUT, start_new_session=True)
    statuses: list[tuple[float, m.ServiceStatus]] = []
    try:
        with Bus(cfg.bus, "feeder", status=False) as bus:
            bus.subscribe(topics.status_topic("learner"), lambda s: statuses.append((time.monotonic(), s)))
            from dlfo.runtime.introspect import wait_ready

            wait_ready(bus, ["learner"], timeout_s=60)
            events, applied, pairs = _synthetic_trajectories(4, 40, cfg.learner.correspondences, 0.05)
            pub_e, pub_a, pub_p = (bus.publisher(t) for t in (topics.COLLECT_EVENTS, topics.ROBOT_APPLIED,
                                                              topics.REGISTRATION_PAIRS))
            time.sleep(0.5)
            for msg in sorted(events + applied + pairs, key=lambda x: x.stamp_ns):
                {m.TrajectoryEvent: pub_e, m.AppliedInput: pub_a, m.Correspondences: pub_p}[type(msg)].put(msg)
            wait_for(lambda: statuses and statuses[-1][1].info.get("training"), 60, what="a round in training")
            t_train = time.monotonic()
            # while it trains: 200 more applied inputs and pairs at 50 Hz
            extra = applied[-200:]
            for a, p in zip(extra, pairs[-200:], strict=False):
                pub_a.put(a.model_copy())
                pub_p.put(p.model_copy())
                time.sleep(0.02)
            still_training = statuses[-1][1].info.get("training")
            time.sleep(1.0)
            final = statuses[-1][1]
            stopped_in_round = final.info.get("training")
            # A stop signal to the group, as the launcher sends it, where the worker (and the
            # pool's resource tracker) die and the round fails before the service has handled
            # its own signal (0.5 s later here).
            for child in psutil.Process(proc.pid).children(recursive=True):
                child.send_signal(signal.SIGTERM)
            time.sleep(0.5)
    finally:
        stop_process(proc, timeout_s=15.0)
    assert still_training, "the round ended before the extra samples were sent: make it longer"
    assert stopped_in_round
    # the round is abandoned, not failed: no error, no traceback, a clean exit
    log_text = log_path.read_text()
    assert proc.returncode == 0, log_text[-2000:]
    assert "training round failed" not in log_text and "Traceback" not in log_text, log_text[-2000:]
    assert "training round abandoned: stopping" in log_text, log_text[-2000:]
    sent = len(applied) + len(extra)
    assert final.counters.get("sub:robot/applied") == sent
    assert final.counters.get("sub:registration/pairs") == len(pairs) + len(extra)
    # status every 0.2 s, also while training: no window missed
    times = [t for t, _ in statuses if t >= t_train]
    assert len(times) >= 10
    assert max(np.diff(times)) < 0.6, f"status gap {max(np.diff(times)):.2f} s while training"
