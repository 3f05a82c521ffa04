"""Readable views of dlfo messages: JSON mirrors against their schemas, Foxglove protobuf
messages through an independent decoder, and the run clock."""

from __future__ import annotations

import hashlib

import jsonschema
import numpy as np
import orjson
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from dlfo.recording.views import (
    WALL_MIN_NS,
    RunClock,
    ViewConverter,
    json_mirror,
    json_schema,
    resolve_time_base,
)
from dlfo.wire import messages as m

STATE = m.RobotState(stamp_ns=2_000_000_000, position=[1.0, 2.0, 0.0], orientation=[1.0, 0, 0, 0],
                     linear_velocity=[0.5, 0, 0])
BLOB = bytes(range(50))
SAMPLES = [
    STATE,
    m.WheelCommand(stamp_ns=5, left=0.5, right=-0.5, model_version="v3"),
    m.AppliedInput(stamp_ns=5, left=0.1, right=0.2, state_after=STATE),
    m.AppliedInput(stamp_ns=5, left=0.1, right=0.2),
    m.ControllerStatus(stamp_ns=5, position_error_m=float("nan"), model_version="v2"),
    m.ModelWeights(version=4, sha256=hashlib.sha256(BLOB).hexdigest(), architecture="a",
                   blob=np.frombuffer(BLOB, np.uint8), metrics={"loss": 0.25}),
    m.Correspondences(src=np.ones((40, 3), "<f4"), dst=np.ones((40, 3), "<f4"), scan_stamps_ns=(1, 2)),
    m.ReferenceTrajectory(kind="circle", samples=np.zeros((3, 4)), params={"radius_m": 2.0}),
    m.ServiceStatus(service="learner", info={"last_round_loss": 0.1, "nested": {"a": [1, 2]}}, rates_hz={"x": 1.0}),
    m.TrajectoryEvent(event="start", index=0, initial_state=STATE),
    m.SimCommand(action="reset", pose=(1.0, 2.0, 0.5)),
    m.ControllerCommand(action="select_model", model="nominal"),
    m.WheelOdometry(left=1.0, right=1.0),
    m.Tick(sim_time_s=1.5, step=30),
    m.RunPhase(phase="evaluate", detail="empty"),
    m.DynamicsChange(stamp_ns=20, since_ns=10, error_m=0.02, baseline_m=0.004, model_version="v3", source="prediction"),
]


def test_every_mirrored_type_has_a_sample_here():
    from dlfo.recording.views import NO_MIRROR

    mirrored = {c for c in m.MESSAGE_TYPES.values() if not issubclass(c, NO_MIRROR)}
    assert mirrored == {type(s) for s in SAMPLES}


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda s: type(s).__name__)
def test_json_mirror_matches_its_schema(msg):
    schema = json_schema(type(msg))
    jsonschema.Draft202012Validator.check_schema(schema)
    doc = orjson.loads(json_mirror(msg, 7_000_000_123))
    jsonschema.validate(doc, schema)
    assert doc["timestamp"] == {"sec": 7, "nsec": 123}
    assert "blob" not in doc
    if isinstance(msg, m.ModelWeights):
        assert doc["blob_bytes"] == len(BLOB) and doc["version"] == 4
    if isinstance(msg, m.RobotState):
        assert doc["position"] == [1.0, 2.0, 0.0]  # plottable numbers, not base64


def test_a_wrong_mirror_fails_its_schema():
    doc = orjson.loads(json_mirror(m.WheelCommand(left=1.0, right=2.0), 5))
    doc["left"] = "fast"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(doc, json_schema(m.WheelCommand))


def test_stamp_from_another_clock_is_kept_aside():
    msg = m.Diagnostic(source="x", code="c")  # stamped with UNIX time by default
    doc = orjson.loads(json_mirror(m.ServiceStatus(service="s", stamp_ns=msg.stamp_ns), 42))
    assert doc["stamp_ns"] == 42 and doc["source_stamp_ns"] == msg.stamp_ns
    assert doc["source_timestamp"]["sec"] == msg.stamp_ns // 10**9
    jsonschema.validate(doc, json_schema(m.ServiceStatus))


def test_run_clock_sim_follows_sim_stamps_and_increases():
    c = RunClock("sim")
    c.observe(1_000)
    assert c.log_time() == 1_000
    c.observe(500)  # an older simulation stamp never moves the clock back
    c.observe(WALL_MIN_NS + 5)  # nor does a UNIX stamp
    assert c.log_time() == 1_001
    assert c.stamp_of(700, 1_001) == 700
    assert c.stamp_of(WALL_MIN_NS + 5, 1_001) == 1_001
    w = RunClock("wall")
    assert w.stamp_of(700, WALL_MIN_NS + 9) == WALL_MIN_NS + 9
    assert resolve_time_base("auto", "lockstep") == "sim" and resolve_time_base("auto", "realtime") == "wall"


def _decode(view):
    """Decode a protobuf view with only its own schema (a FileDescriptorSet)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(view.schema.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(view.schema.name))
    return cls.FromString(view.data)


def test_scene_views_decode_with_their_own_schemas():
    conv = ViewConverter(max_points=100, path_every=1, path_emit_every=1)
    pts = np.random.default_rng(0).normal(size=(1000, 3)).astype("<f4")
    pts[::7] = np.nan
    ext = np.eye(4)
    ext[2, 3] = 0.3
    cloud = m.PointCloud(stamp_ns=10, points=pts, extrinsic=ext)
    tf = conv.frames("dlfo/r/lidar/points", cloud, 10)
    assert conv.frames("dlfo/r/lidar/points", cloud, 20) == []  # unchanged extrinsic: once per second
    [view] = conv.views("dlfo/r/lidar/points", cloud, 10)
    pc = _decode(view)
    assert view.topic == "/r/lidar/points" and pc.frame_id == "r/lidar"
    assert 0 < len(pc.data) // pc.point_stride <= 100
    assert np.isfinite(np.frombuffer(pc.data, "<f4")).all()  # no-return rows are dropped
    t = _decode(tf[0])
    assert (t.parent_frame_id, t.child_frame_id, t.translation.z) == ("r/base_link", "r/lidar", 0.3)
    views = {v.topic: v for v in
             conv.frames("dlfo/r/state/truth", STATE, 11) + conv.views("dlfo/r/state/truth", STATE, 11)}
    assert {"/tf", "/r/state/truth", "/r/state/truth/pose", "/r/path/actual"} <= set(views)
    assert _decode(views["/tf"]).child_frame_id == "r/base_link"
    log = _decode(conv.views("dlfo/r/diagnostics", m.Diagnostic(level="error", source="sim", code="refused",
                                                                 detail="NaN", count=3), 12)[0])
    assert log.level == 4 and log.name == "sim" and "refused: NaN" in log.message and "(x3)" in log.message
    assert log.timestamp.nanos == 12
