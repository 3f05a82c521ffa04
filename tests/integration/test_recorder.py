"""Recording, replay and crash recovery of MCAP files, across real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from dlfo.recording import mcaplog
from dlfo.runtime.bus import Bus
from dlfo.wire import codec, topics
from dlfo.wire import messages as m
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

TRAFFIC = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from dlfo.runtime.bus import Bus
    from dlfo.config import load_config
    from dlfo.wire import messages as m, topics
    n, period = int(sys.argv[1]), float(sys.argv[2])
    cfg = load_config(None, sys.argv[3:])
    with Bus(cfg.bus, "traffic", status=False) as bus:
        clouds = bus.publisher(topics.LIDAR_POINTS)
        cmds = bus.publisher(topics.CMD_WHEELS)
        states = bus.publisher(topics.STATE_TRUTH)
        time.sleep(0.8)
        rng = np.random.default_rng(0)
        for i in range(n):
            clouds.put(m.PointCloud(points=rng.normal(size=(500, 3)).astype("<f4"), scan_index=i))
            cmds.put(m.WheelCommand(left=i * 0.1, right=-i * 0.1))
            states.put(m.RobotState(position=[i * 0.01, 0, 0], orientation=[1, 0, 0, 0]))
            print(time.time_ns(), flush=True)
            time.sleep(period)
        time.sleep(0.5)
    """
)


def _record(path, bus_sets, *extra):
    return subprocess.Popen(
        dlfo_argv("record", "-o", str(path), *set_args(bus_sets), *extra),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )


def _wait_recorder_up(bus_cfg):
    got = []
    with Bus(bus_cfg.bus, "probe", liveliness=False, status=False) as bus:
        bus.subscribe(topics.status_topic("recorder"), got.append)
        wait_for(lambda: got, 20, what="recorder status")


def _payloads(path, prefix):
    return [(s.key, s.payload) for s in mcaplog.iter_samples(path) if s.key.startswith(prefix)]


def test_record_replay_record_is_identical(tmp_path, bus_cfg, bus_sets):
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    robot = bus_cfg.bus.robot_id
    rec = _record(first, bus_sets)
    try:
        _wait_recorder_up(bus_cfg)
        traffic = subprocess.run([sys.executable, "-c", TRAFFIC, "30", "0.03", *bus_sets], timeout=60,
                                 capture_output=True, text=True)
        assert traffic.returncode == 0, traffic.stderr
    finally:
        stop_process(rec)
    assert rec.returncode == 0, rec.stderr.read() if rec.stderr else ""
    original = [p for p in _payloads(first, f"dlfo/{robot}/") if "/status/" not in p[0]]
    assert len(original) == 90

    # The file opens in a seeking reader and carries the readable views; each raw sweep
    # is stored once (as its payload: no foxglove.PointCloud copy of lidar/points).
    with open(first, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name for s in summary.schemas.values()}
    assert {"foxglove.PoseInFrame", "foxglove.FrameTransform", "dlfo.PointCloud", "dlfo.view.WheelCommand"} <= schemas
    assert "foxglove.PointCloud" not in schemas

    rec2 = _record(second, bus_sets)
    try:
        _wait_recorder_up(bus_cfg)
        out = subprocess.run(dlfo_argv("replay", str(first), "--speed", "1.0", *set_args(bus_sets)),
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
    finally:
        stop_process(rec2)
    replayed = [p for p in _payloads(second, f"dlfo/{robot}/") if "/status/" not in p[0]]
    original_keys = {k for k, _ in original}
    replayed = [p for p in replayed if p[0] in original_keys]
    assert replayed == original  # same bytes, same order


def test_sigkilled_recorder_leaves_a_recoverable_file(tmp_path, bus_cfg, bus_sets):
    path, fixed = tmp_path / "crash.mcap", tmp_path / "fixed.mcap"
    rec = _record(path, bus_sets, "--set", "recorder.flush_period_s=1.0")
    try:
        _wait_recorder_up(bus_cfg)
        traffic = subprocess.Popen([sys.executable, "-c", TRAFFIC, "80", "0.05", *bus_sets],
                                   stdout=subprocess.PIPE, text=True)
        sent = []
        for line in traffic.stdout:
            sent.append(int(line))
            if len(sent) == 60:
                break
        kill_ns = time.time_ns()
        os.killpg(rec.pid, signal.SIGKILL)
        rec.wait(5)
        traffic.kill()
        traffic.wait(5)
    finally:
        stop_process(rec)
    with open(path, "rb") as f:  # no footer: a seeking reader cannot open it
        with pytest.raises(McapError):
            list(make_reader(f).iter_messages())
    out = subprocess.run(dlfo_argv("record", "--recover", str(path), "-o", str(fixed)),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    key = f"dlfo/{bus_cfg.bus.robot_id}/cmd/wheels"
    recovered = [codec.decode(s.payload, m.WheelCommand) for s in mcaplog.iter_samples(fixed, [key])]
    # every command sent more than ~1 s (the flush period, plus slack for delivery) before
    # the kill is in the recovered file
    older = [i for i, t in enumerate(sent) if kill_ns - t > 1.3e9]
    assert older, "traffic did not run long enough"
    got = {round(c.left * 10) for c in recovered}
    assert set(older) <= got
    assert len(recovered) >= len(sent) - 30
