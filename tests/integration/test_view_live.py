"""``dlfo view`` while the sim profile runs, read by independent WebSocket clients.

The profile is ``deploy/profiles/sim.yaml`` with its router, recorder output and view
port moved to free ones. Clients:

- the official ``@foxglove/ws-protocol`` client under node (``ws_client/client.mjs``;
  ``deploy/setup.sh`` installs it);
- a client written here on the ``websockets`` package, from the protocol alone.

Both subscribe to a cloud, a transform and a plot channel; every message they get is
decoded with the schema the server advertised (protobuf through ``google.protobuf``,
JSON through ``jsonschema``).
"""

from __future__ import annotations

import asyncio
import base64
import json
import re
import shutil
import struct
import subprocess
import uuid
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import yaml
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from tests.conftest import REPO, dlfo_argv, free_port, set_args, stop_process, wait_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150)]

CLIENT = Path(__file__).parent / "ws_client"
COUNT = 3
#: foxglove-sdk's server sends a channel's advertisement before it records the channel as
#: advertised to that client; a subscription that arrives in between (a loaded machine,
#: a quick client) is refused with this status and never served. The clients here
#: subscribe again when they see it.
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")


@pytest.fixture(scope="module")
def sim_profile(tmp_path_factory):
    """The sim profile on free ports, shared by this module's clients; yields (view port,
    robot id)."""
    tmp_path = tmp_path_factory.mktemp("sim_profile")
    profile = yaml.safe_load((REPO / "deploy/profiles/sim.yaml").read_text())
    names = [s["name"] for s in profile["services"]]
    assert "view" in names and "sim_robot" in names
    port, view_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = "v" + uuid.uuid4().hex[:8]
    profile["router"] = {"listen": [endpoint]}
    profile["set"] = [s for s in profile.get("set", []) if not s.startswith("bus.connect=")]
    for spec in profile["services"]:
        spec["set"] = [s for s in spec.get("set", []) if not s.startswith(("recorder.output=", "view.port="))]
        if spec["name"] == "recorder":
            spec["set"].append(f"recorder.output={tmp_path / 'sim.mcap'}")
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(profile))
    sets = [f"bus.connect=[{endpoint}]", f"bus.robot_id={robot}", f"view.port={view_port}"]
    proc = subprocess.Popen(dlfo_argv("launch", str(path), *set_args(sets)), cwd=REPO,
                            stdout=open(tmp_path / "launch.log", "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        wait_port(view_port, 60)
        yield view_port, robot
    finally:
        stop_process(proc, 10)


def _topics(robot):
    return {"cloud": f"/{robot}/lidar/points", "tf": "/tf", "plot": f"/{robot}/state/truth"}


def _protobuf_class(schema_name: str, schema_b64: str):
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _check(channels: dict, messages: list[tuple[str, bytes]], robot: str) -> None:
    """Decode every message with its advertised schema; check the scene makes sense."""
    t = _topics(robot)
    assert channels[t["cloud"]]["schemaName"] == "foxglove.PointCloud"
    assert channels[t["tf"]]["schemaName"] == "foxglove.FrameTransform"
    assert channels[t["plot"]]["encoding"] == "json"
    got = {topic: 0 for topic in t.values()}
    children = set()
    for topic, data in messages:
        ch = channels[topic]
        got[topic] += 1
        if ch["encoding"] == "protobuf":
            msg = _protobuf_class(ch["schemaName"], ch["schema"]).FromString(data)
            if ch["schemaName"] == "foxglove.PointCloud":
                assert msg.point_stride == 12 and msg.frame_id == f"{robot}/lidar"
                pts = np.frombuffer(msg.data, "<f4").reshape(-1, 3)
                assert 0 < len(pts) <= 8000 and np.isfinite(pts).all()
            else:
                children.add(msg.child_frame_id)
        else:
            value = json.loads(data)
            jsonschema.validate(value, json.loads(ch["schema"]))
            assert len(value["position"]) == 3 and isinstance(value["position"][0], float)
    assert all(n >= COUNT for n in got.values()), got
    assert f"{robot}/base_link" in children


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_official_client_receives_decodable_cloud_transform_and_plot(sim_profile):
    if not (CLIENT / "node_modules/@foxglove/ws-protocol").exists():
        pytest.fail("the node client is not installed: "
                    "run deploy/setup.sh (npm install in tests/integration/ws_client)")
    port, robot = sim_profile
    t = _topics(robot)
    out = subprocess.run(["node", str(CLIENT / "client.mjs"), f"ws://127.0.0.1:{port}", ",".join(t.values()),
                          str(COUNT), "40000"], capture_output=True, text=True, timeout=60)
    lines = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert out.returncode == 0, (out.stdout[-1500:], out.stderr[-1500:])
    info = next(e for e in lines if e["op"] == "serverInfo")
    assert robot in info["name"]
    channels = {e["topic"]: e for e in lines if e["op"] == "advertise"}
    messages = [(e["topic"], base64.b64decode(e["data"])) for e in lines if e["op"] == "message"]
    _check(channels, messages, robot)


async def _protocol_client(port: int, wanted: set[str], count: int, log_times: list | None = None,
                           times: list | None = None) -> tuple[dict, list]:
    """A minimal Foxglove WebSocket client: advertise -> subscribe -> binary messages
    (their log times into ``log_times``, the server's time broadcasts into ``times``)."""
    import websockets

    channels, subs, messages = {}, {}, []
    log_times = [] if log_times is None else log_times
    times = [] if times is None else times
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        while True:
            frame = await asyncio.wait_for(ws.recv(), 30)
            if isinstance(frame, str):
                msg = json.loads(frame)
                new = []
                if msg["op"] == "advertise":
                    for ch in msg["channels"]:
                        if ch["topic"] in wanted and ch["topic"] not in channels:
                            channels[ch["topic"]] = ch
                            subs[len(subs) + 1] = ch["topic"]
                            new.append({"id": len(subs), "channelId": ch["id"]})
                elif msg["op"] == "status" and (lost := UNKNOWN_CHANNEL.search(msg.get("message", ""))):
                    # the server's race (see UNKNOWN_CHANNEL): ask again under a new subscription id
                    ch = next(c for c in channels.values() if c["id"] == int(lost.group(1)))
                    await asyncio.sleep(0.05)
                    subs[len(subs) + 1] = ch["topic"]
                    new.append({"id": len(subs), "channelId": ch["id"]})
                if new:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if frame[0] == 2:  # 2: time
                times.append(struct.unpack_from("<Q", frame, 1)[0])
            if frame[0] != 1:  # 1: message data
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            log_times.append(log_time)
            topic = subs[sub_id]
            if sum(1 for t, _ in messages if t == topic) < count:
                messages.append((topic, bytes(frame[13:])))
            if all(sum(1 for t, _ in messages if t == w) >= count for w in wanted):
                return channels, messages


def test_view_on_a_taken_port_is_a_clear_error(bus_sets):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = subprocess.run(dlfo_argv("view", "--port", str(port), *set_args(bus_sets)), capture_output=True,
                             text=True, timeout=60)
    assert out.returncode == 1
    assert f"cannot serve Foxglove on 127.0.0.1:{port}" in out.stderr


def test_protocol_client_receives_decodable_cloud_transform_and_plot(sim_profile):
    port, robot = sim_profile
    channels, messages = asyncio.run(asyncio.wait_for(
        _protocol_client(port, set(_topics(robot).values()), COUNT), 60))
    _check(channels, messages, robot)


def test_lockstep_view_is_on_simulation_time(tmp_path, bus_sets):
    """With the lockstep simulator the view's log times and stamps are simulation time,
    and the server broadcasts it."""
    from dlfo.recording.views import WALL_MIN_NS

    port = free_port()
    robot = next(s.split("=", 1)[1] for s in bus_sets if s.startswith("bus.robot_id="))
    sets = bus_sets + ["sim.clock=lockstep", "sim.lockstep_timeout_s=0.05", "sim.world=empty"]
    log = open(tmp_path / "services.log", "w")
    procs = [subprocess.Popen(dlfo_argv(*args, *set_args(sets)), stdout=log, stderr=subprocess.STDOUT,
                              start_new_session=True)
             for args in (["run", "sim_robot"], ["view", "--port", str(port), "--set", "view.raw_clouds=true"])]
    try:
        wait_port(port, 60)
        log_times, times = [], []
        channels, messages = asyncio.run(asyncio.wait_for(_protocol_client(
            port, {"/tf", f"/{robot}/state/truth"}, COUNT, log_times, times), 60))
    finally:
        for p in procs:
            stop_process(p)
        log.close()
    assert log_times and max(log_times) < WALL_MIN_NS
    assert times and max(times) < WALL_MIN_NS
    for topic, data in messages:
        if channels[topic]["encoding"] == "json":
            value = json.loads(data)
            assert value["stamp_ns"] < WALL_MIN_NS and value["timestamp"]["sec"] < 10**9
