"""A lockstep recording read back by independent readers.

The simulator, LiDAR ingest and the recorder run as processes; this test drives the
robot in lockstep and publishes what the rest of the system would (phases, reference,
controller status, a model push, collection events, correspondences, a diagnostic).
Then the file is read without dlfo's own reader where a standard one exists:

- protobuf channels with ``mcap-protobuf-support`` and the schemas in the file;
- JSON channels parsed and validated against their channel's JSON schema
  (``jsonschema``, draft 2020-12);
- the bus payload channels (``application/vnd.dlfo``, kept for byte-exact replay and
  training) with dlfo's codec; each one that is not a raw sweep has a readable twin.

Any other channel, or any message that does not decode or validate, fails the test.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import time
from collections import Counter, defaultdict

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from dlfo.learning.dataset import Recording
from dlfo.recording.views import WALL_MIN_NS
from dlfo.runtime.bus import Bus
from dlfo.runtime.introspect import wait_ready
from dlfo.wire import codec, topics
from dlfo.wire import messages as m
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

LOCKSTEP = ["sim.clock=lockstep", "lidar_ingest.lossless=true", "sim.world=room"]
COLLECT_STEPS, EVAL_STEPS = 30, 45


def _start(args, sets, log):
    return subprocess.Popen(dlfo_argv(*args, *set_args(sets)), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


def _drive(bus, states, cmd, status, steps):
    """One command per received state (the lockstep loop), stamped with the state."""
    for _ in range(steps):
        n = len(states)
        s = states[-1]
        cmd.put(m.WheelCommand(stamp_ns=s.stamp_ns, left=1.0, right=1.2))
        status.put(m.ControllerStatus(stamp_ns=s.stamp_ns, model_version="v1", reference_kind="circle",
                                      position_error_m=0.01 * n, yaw_error_rad=0.001))
        wait_for(lambda n=n: len(states) > n, 20, what="the next simulated state")


def _record_lockstep(tmp_path, bus_cfg, bus_sets):
    """A recording of a short lockstep run; returns (path, phase stamps)."""
    out = tmp_path / "run.mcap"
    sets = bus_sets + LOCKSTEP
    log = open(tmp_path / "services.log", "w")
    procs = [_start(["record", "-o", str(out)], sets, log), _start(["run", "sim_robot"], sets, log),
             _start(["run", "lidar_ingest"], sets, log)]
    phase_stamps = {}
    try:
        with Bus(bus_cfg.bus, "driver") as bus:
            states: list[m.RobotState] = []
            bus.subscribe(topics.STATE_TRUTH, states.append)
            cmd = bus.publisher(topics.CMD_WHEELS, lossless=True)
            status = bus.publisher(topics.CONTROLLER_STATUS)
            phase = bus.publisher(topics.RUN_PHASE)
            events = bus.publisher(topics.COLLECT_EVENTS)
            ref = bus.publisher(topics.REFERENCE)
            weights = bus.publisher(topics.MODEL_WEIGHTS)
            pairs = bus.publisher(topics.REGISTRATION_PAIRS)
            wait_ready(bus, ["recorder", "sim_robot", "lidar_ingest"], timeout_s=90)
            time.sleep(0.3)
            cmd.put(m.WheelCommand(stamp_ns=0, left=0.0, right=0.0))  # the first step
            wait_for(lambda: states, 30, what="the first simulated state")
            time.sleep(0.2)
            now = states[-1].stamp_ns
            phase_stamps["collect"] = now
            phase.put(m.RunPhase(stamp_ns=now, phase="collect"))
            events.put(m.TrajectoryEvent(stamp_ns=now, event="start", index=0, steps=COLLECT_STEPS,
                                         initial_state=states[-1]))
            samples = np.array([[t, 2 * np.cos(t / 3), 2 * np.sin(t / 3), t / 3] for t in np.linspace(0, 20, 41)])
            ref.put(m.ReferenceTrajectory(stamp_ns=now, kind="circle", samples=samples))
            _drive(bus, states, cmd, status, COLLECT_STEPS)
            blob = np.arange(64, dtype=np.uint8)
            # a model push and a diagnostic stamped in UNIX time, as services send them
            weights.put(m.ModelWeights(version=1, sha256=hashlib.sha256(blob.tobytes()).hexdigest(),
                                       architecture="test", metrics={"heldout_pos_err_m": 0.02}, blob=blob))
            pairs.put(m.Correspondences(stamp_ns=states[-1].stamp_ns, src=np.ones((40, 3), "<f4"),
                                        dst=np.ones((40, 3), "<f4"), requested=40))
            bus.diagnostic("test_problem", "a problem for the log panel", key="cmd/wheels", level="error")
            events.put(m.TrajectoryEvent(stamp_ns=states[-1].stamp_ns, event="end", index=0, steps=COLLECT_STEPS))
            phase_stamps["evaluate"] = states[-1].stamp_ns
            phase.put(m.RunPhase(stamp_ns=states[-1].stamp_ns, phase="evaluate", detail="empty"))
            time.sleep(0.5)
            _drive(bus, states, cmd, status, EVAL_STEPS)
            time.sleep(1.5)  # the ingest's last scans and the bus status reach the recorder
    finally:
        for p in procs:
            stop_process(p, 10)
        log.close()
    assert procs[0].returncode == 0, (tmp_path / "services.log").read_text()[-2000:]
    return out, phase_stamps


def _stamp_ns(decoded):
    ts = getattr(decoded, "timestamp", None)
    return None if ts is None else ts.seconds * 1_000_000_000 + ts.nanos


def test_every_channel_reads_with_independent_readers_on_one_clock(tmp_path, bus_cfg, bus_sets):
    path, phase_stamps = _record_lockstep(tmp_path, bus_cfg, bus_sets)
    robot = bus_cfg.bus.robot_id
    protobuf = DecoderFactory()
    counts: Counter = Counter()
    by_encoding: dict[str, set] = defaultdict(set)
    sources: set[str] = set()
    logs, plot_values, stamps = [], [], []
    payload_stamps: dict[str, list[int]] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f)
        metadata = {r.name: r.metadata for r in reader.iter_metadata()}
        validators = {}
        for schema, channel, message in reader.iter_messages():
            topic, enc = channel.topic, channel.message_encoding
            counts[topic] += 1
            by_encoding[enc].add(topic)
            assert message.log_time < WALL_MIN_NS and message.publish_time < WALL_MIN_NS, (topic, message.log_time)
            if channel.metadata.get("source"):
                sources.add(channel.metadata["source"])
            if enc == "protobuf":
                assert schema is not None and schema.encoding == "protobuf", topic
                decoded = protobuf.decoder_for(enc, schema)(message.data)
                stamp = _stamp_ns(decoded)
                if stamp is not None:
                    stamps.append((topic, stamp))
                if schema.name == "foxglove.Log":
                    logs.append(decoded)
            elif enc == "json":
                assert schema is not None and schema.encoding == "jsonschema", topic
                if schema.id not in validators:
                    doc = json.loads(schema.data)
                    jsonschema.Draft202012Validator.check_schema(doc)
                    validators[schema.id] = jsonschema.Draft202012Validator(doc)
                value = json.loads(message.data)
                validators[schema.id].validate(value)
                stamps.append((topic, value["timestamp"]["sec"] * 1_000_000_000 + value["timestamp"]["nsec"]))
                assert value["stamp_ns"] < WALL_MIN_NS, topic
                if topic == f"/{robot}/controller/status":
                    plot_values.append(value["position_error_m"])
            elif enc == codec.MIME:
                msg = codec.decode(message.data)  # dlfo's codec: the byte-exact bus payload
                payload_stamps[topic].append(msg.stamp_ns)
            else:
                pytest.fail(f"channel {topic} has message encoding {enc!r}, which no reader here decodes")

    # one clock, and the file says which
    assert metadata["time"]["base"] == "sim"
    assert all(s < WALL_MIN_NS for _, s in stamps), [t for t, s in stamps if s >= WALL_MIN_NS][:5]
    # every bus payload but the raw sweeps has a readable twin
    for topic in by_encoding[codec.MIME]:
        assert topic in sources or topic.endswith("/lidar/points"), f"{topic} has no readable channel"
    expected = {"/tf", f"/{robot}/lidar/scan", f"/{robot}/state/truth", f"/{robot}/state/truth/pose",
                f"/{robot}/cmd/wheels", f"/{robot}/controller/status", f"/{robot}/model/weights",
                f"/{robot}/reference/path", f"/{robot}/diagnostics", f"/{robot}/status/sim_robot",
                f"/{robot}/robot/applied", f"/{robot}/collect/events", f"/{robot}/registration/pairs"}
    assert expected <= set(counts), expected - set(counts)
    assert plot_values and all(isinstance(v, float) for v in plot_values)
    assert any(e.name == "driver" and "test_problem" in e.message and e.level == 4 for e in logs)
    # each sweep once per topic: raw sweeps as payloads only, scans as Foxglove clouds only
    assert f"/{robot}/lidar/points" not in counts and f"dlfo/{robot}/lidar/scan" not in counts
    # the evaluation phase kept no raw sweeps and thinned the scans
    sweeps = payload_stamps[f"dlfo/{robot}/lidar/points"]
    assert len(sweeps) >= COLLECT_STEPS and max(sweeps) <= phase_stamps["evaluate"] + 60_000_000
    scans = [s for t, s in stamps if t == f"/{robot}/lidar/scan" and s > phase_stamps["evaluate"] + 60_000_000]
    assert 0 < len(scans) <= EVAL_STEPS // 20 + 2
    # training still reads the recording
    rec = Recording.from_mcap([path], robot_id=robot)
    assert len(rec.commands) >= COLLECT_STEPS + EVAL_STEPS and len(rec.applied) >= COLLECT_STEPS
    assert len(rec.clouds) == len(sweeps) and [e.event for e in rec.events] == ["start", "end"]
