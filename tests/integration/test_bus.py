"""Two processes exchange typed messages through a router process."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

PUBLISHER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from dlfo.runtime.bus import Bus
    from dlfo.config import load_config
    from dlfo.wire import messages as m, topics
    cfg = load_config(None, sys.argv[1:])
    with Bus(cfg.bus, "pubproc") as bus:
        pub = bus.publisher(topics.LIDAR_POINTS)
        cmd = bus.publisher(topics.CMD_WHEELS)
        time.sleep(0.8)
        for i in range(40):
            pub.put(m.PointCloud(points=np.full((1000, 3), i, dtype="<f4"), scan_index=i))
            if i == 10:
                bus.session.put(pub.key, b"\\x00garbage bytes on the cloud key")
                bus.session.put(cmd.key, b"DLFO garbage")
            cmd.put(m.WheelCommand(left=float(i), right=-float(i)))
            time.sleep(0.02)
        time.sleep(0.5)
    """
)


def test_typed_messages_cross_processes_and_survive_garbage(bus_cfg, bus_sets):
    clouds, cmds, diags = [], [], []
    with Bus(bus_cfg.bus, "subproc") as bus:
        bus.subscribe(topics.LIDAR_POINTS, clouds.append)
        bus.subscribe(topics.CMD_WHEELS, cmds.append)
        bus.subscribe(topics.DIAGNOSTICS, diags.append)
        proc = subprocess.run([sys.executable, "-c", PUBLISHER, *bus_sets], timeout=40, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        wait_for(lambda: len(cmds) >= 40, 5, what="all commands")
        sub_cloud = bus._entities[0]
    # Every command arrived in order, typed; clouds after the garbage still arrived.
    assert [c.left for c in cmds] == [float(i) for i in range(40)]
    assert all(isinstance(c, m.WheelCommand) and c.robot_id == bus_cfg.bus.robot_id for c in cmds)
    assert clouds and max(c.scan_index for c in clouds) == 39
    assert clouds[-1].points.shape == (1000, 3) and float(clouds[-1].points[0, 0]) == 39.0
    # The garbage was counted and reported, naming the key and the problem.
    assert sub_cloud.rejected == 1
    details = " ".join(d.detail + d.key for d in diags)
    assert "lidar/points" in details and "cmd/wheels" in details and "bad magic" in details


def test_weights_reach_a_late_joiner(bus_cfg):
    blob = np.frombuffer(os.urandom(2_000_000), np.uint8)
    with Bus(bus_cfg.bus, "learner") as pub_bus:
        pub = pub_bus.publisher(topics.MODEL_WEIGHTS)
        pub.put(m.ModelWeights(version=3, sha256=hashlib.sha256(blob).hexdigest(), architecture="x", blob=blob))
        time.sleep(0.3)
        got = []
        with Bus(bus_cfg.bus, "controller") as sub_bus:  # joins after the publication
            sub_bus.subscribe(topics.MODEL_WEIGHTS, got.append)
            wait_for(lambda: got, 10, what="cached weights")
    assert got[0].version == 3 and hashlib.sha256(got[0].blob.tobytes()).hexdigest() == got[0].sha256


def test_liveliness_token_disappears_when_a_service_is_killed(bus_cfg, bus_sets):
    script = "import sys, time\nfrom dlfo.runtime.bus import Bus\nfrom dlfo.config import load_config\n" \
             "b = Bus(load_config(None, sys.argv[1:]).bus, 'victim')\nprint('up', flush=True)\ntime.sleep(60)\n"
    proc = subprocess.Popen([sys.executable, "-c", script, *bus_sets], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "up"
        events: list[str] = []
        lock = threading.Lock()
        with Bus(bus_cfg.bus, "watcher", mode="client") as bus:
            key = f"dlfo/{bus_cfg.bus.robot_id}/alive/victim"

            def on_token(sample):
                with lock:
                    events.append(str(sample.kind))

            sub = bus.session.liveliness().declare_subscriber(key, on_token, history=True)
            wait_for(lambda: any("PUT" in e for e in events), 5, what="token")
            proc.send_signal(signal.SIGKILL)
            wait_for(lambda: any("DELETE" in e for e in events), 5, what="token removal")
            sub.undeclare()
    finally:
        proc.kill()
        proc.wait(5)


@pytest.mark.exclusive  # a rate measured against the wall clock
def test_status_reports_sample_counts_as_rates(bus_cfg):
    got = []
    with Bus(bus_cfg.bus, "rates", status=False) as bus:
        bus.subscribe(topics.CMD_WHEELS, got.append)
        pub = bus.publisher(topics.CMD_WHEELS)
        time.sleep(0.3)
        bus.status_message()  # starts the rate window
        t0 = time.monotonic()
        for i in range(20):
            pub.put(m.WheelCommand(left=float(i), right=0.0))
        wait_for(lambda: len(got) == 20, 5, what="20 commands")
        counts = bus.sample_counts()
        time.sleep(0.2)
        status = bus.status_message()
        elapsed = time.monotonic() - t0
    assert counts["pub:cmd/wheels"] == 20 and counts["sub:cmd/wheels"] == 20
    # 20 samples in the window since the previous status: the rate is 20 / window length.
    assert status.rates_hz["pub:cmd/wheels"] == pytest.approx(20 / elapsed, rel=0.3)
    assert [c.seq for c in got] == list(range(1, 21)) and got[0].robot_id == bus_cfg.bus.robot_id


SHM_PUBLISHER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from dlfo.runtime.bus import Bus
    from dlfo.config import load_config
    cfg = load_config(None, sys.argv[1:])
    with Bus(cfg.bus, "shm_tx", status=False) as bus:
        time.sleep(0.8)
        for i in range(4):  # shared memory is set up lazily, on the first large sample
            bus.session.put("dlfo/test/shm", np.random.default_rng(i).bytes(1_500_000))
            time.sleep(0.1)
        time.sleep(0.5)
    """
)


def test_large_payload_from_another_process_is_copied_out_of_shared_memory(bus_cfg, bus_sets):
    import numpy as np

    from dlfo.runtime.bus import payload_bytes

    got = []
    with Bus(bus_cfg.bus, "shm_rx", status=False) as rx:
        rx.subscribe_raw("dlfo/test/shm", lambda s: got.append((s.payload.as_shm() is not None,
                                                                payload_bytes(s.payload), s.payload.to_bytes())))
        proc = subprocess.run([sys.executable, "-c", SHM_PUBLISHER, *bus_sets], timeout=30, capture_output=True,
                              text=True)
        assert proc.returncode == 0, proc.stderr
        wait_for(lambda: len(got) == 4, 5, what="four 1.5 MB samples")
    # Same host, above Zenoh's shared-memory threshold: the payloads arrive in shared memory
    # (once it is set up) and the one-copy path reads exactly the bytes to_bytes does.
    assert any(via_shm for via_shm, _, _ in got)
    for i, (_, one_copy, two_copies) in enumerate(got):
        assert one_copy == two_copies == np.random.default_rng(i).bytes(1_500_000)


@pytest.mark.parametrize(("pool_mb", "shm_expected"), [(4.0, True), (1.0, False), (0.0, False)])
def test_shared_memory_pool_size_is_the_configured_one(bus_cfg, bus_sets, pool_mb, shm_expected):
    """1.5 MB samples go through the sender's pool when it holds them (4 MiB), through the
    socket when it does not (1 MiB) or when shared memory is off (0), and arrive intact."""
    got = []
    with Bus(bus_cfg.bus, "shm_rx", status=False) as rx:
        rx.subscribe_raw("dlfo/test/shm", lambda s: got.append((s.payload.as_shm() is not None, s.payload.to_bytes())))
        proc = subprocess.run([sys.executable, "-c", SHM_PUBLISHER, *bus_sets, f"bus.shm_pool_mb={pool_mb}"],
                              timeout=30, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        wait_for(lambda: len(got) == 4, 5, what="four 1.5 MB samples")
    assert any(via_shm for via_shm, _ in got) is shm_expected
    for i, (_, data) in enumerate(got):
        assert data == np.random.default_rng(i).bytes(1_500_000)


def test_a_subscriber_with_bytes_gets_each_message_with_the_bytes_it_was_decoded_from(bus_cfg):
    from dlfo.wire import codec

    got: list[tuple[m.WheelCommand, bytes]] = []
    with Bus(bus_cfg.bus, "learner") as sub_bus, Bus(bus_cfg.bus, "controller") as pub_bus:
        sub_bus.subscribe(topics.CMD_WHEELS, lambda msg, data: got.append((msg, data)), with_bytes=True)
        pub = pub_bus.publisher(topics.CMD_WHEELS)
        sent = {}
        deadline = time.monotonic() + 20
        while len(got) < 5 and time.monotonic() < deadline:  # commands are not queued for a late subscriber
            i = len(sent)
            sent[1000 + i] = m.WheelCommand(stamp_ns=1000 + i, left=0.5 * i, right=-0.25 * i)
            pub.put(sent[1000 + i])
            time.sleep(0.05)
    assert len(got) >= 5, f"{len(got)} of {len(sent)} commands arrived"
    for msg, data in got:
        original = sent[msg.stamp_ns]
        assert isinstance(data, bytes)
        assert (msg.left, msg.right) == (original.left, original.right)
        assert codec.decode(data, m.WheelCommand) == msg  # the very bytes, not another message's
