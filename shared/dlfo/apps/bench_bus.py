"""``dlfo bench bus``: codec cost and typed vs raw Zenoh latency across two processes.

A router runs in this process; a second process publishes, alternately in small blocks,
typed messages through :class:`dlfo.runtime.bus.Bus` and raw bytes of the same size through a
plain zenoh-python publisher with the same QoS. This process receives both, each with the
same delivery: clouds newest-only (a one-slot ring drained by a worker thread, the sensor
class's policy), commands on Zenoh's callback thread. Latency is receive time minus the
send time carried in the message (same host, same clock), so the typed figure adds
encoding in the publisher and decoding plus validation in the subscriber to what raw
bytes cost. Ratios compare the two medians measured in the same run; the streams take
turns at going first. The headline raw stream reads payloads with ``ZBytes.to_bytes``, as
zenoh-python documents; the typed subscriber copies a same-host shared-memory payload out
in one pass instead (:func:`dlfo.runtime.bus.payload_bytes`), so a third stream, raw bytes read
that way, paired with typed clouds in a second, shorter phase (``cloud_vs_one_copy`` vs
``cloud_raw_one_copy``), gives the cost of the codec and validation alone
(``cloud_latency_ratio_vs_raw_one_copy``).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import statistics
import struct
import threading
import time
from typing import Any

import numpy as np
import zenoh

from dlfo.config import BusSection
from dlfo.runtime.bus import _QOS, Bus, payload_bytes
from dlfo.runtime.netutil import free_port
from dlfo.wire import codec, topics
from dlfo.wire.messages import PointCloud, WheelCommand

ROBOT = "bench"
RAW_CLOUD_KEY = "bench/raw/cloud"
RAW_CLOUD_ONE_COPY_KEY = "bench/raw/cloud1"
RAW_CMD_KEY = "bench/raw/cmd"


def _cloud(n_points: int, seed: int = 0) -> PointCloud:
    pts = np.random.default_rng(seed).uniform(-20, 20, size=(n_points, 3)).astype("<f4")
    return PointCloud(points=pts)


def _publisher_process(endpoint: str, n_points: int, rounds: int, block: int, go: Any, done: Any) -> None:
    bus = Bus(BusSection(robot_id=ROBOT, connect=[endpoint]), "bench_pub", status=False)
    typed_cloud = bus.publisher(topics.LIDAR_POINTS)
    typed_cmd = bus.publisher(topics.CMD_WHEELS)
    raw_cloud = bus.session.declare_publisher(RAW_CLOUD_KEY, **_QOS["sensor"])
    raw_cloud1 = bus.session.declare_publisher(RAW_CLOUD_ONE_COPY_KEY, **_QOS["sensor"])
    raw_cmd = bus.session.declare_publisher(RAW_CMD_KEY, **_QOS["command"])
    cloud = _cloud(n_points)
    raw_payload = bytearray(len(codec.encode(cloud)))
    cmd = WheelCommand(left=0.1, right=0.2)
    raw_cmd_payload = bytearray(len(codec.encode(cmd)))
    go.wait(30)

    def send_typed(pub: Any, msg: Any) -> None:
        msg.stamp_ns = time.time_ns()
        pub.put(msg)

    def send_raw(pub: Any, buf: bytearray) -> None:
        struct.pack_into("<q", buf, 0, time.time_ns())
        pub.put(bytes(buf))  # the raw user's serialisation: one copy into a bytes object

    # Phase 0: typed vs raw (the headline); phase 1, shorter: typed vs raw read in one copy.
    # The typed cloud's scan_index names the phase its latency belongs to.
    for phase, n_rounds, raw_pub in ((0, rounds, raw_cloud), (1, max(rounds // 2, 1), raw_cloud1)):
        cloud.scan_index = phase
        _send_rounds(n_rounds, block, [(send_typed, typed_cloud, cloud), (send_raw, raw_pub, raw_payload)],
                     [(send_typed, typed_cmd, cmd), (send_raw, raw_cmd, raw_cmd_payload)] if phase == 0 else [])
    time.sleep(0.3)
    done.set()
    bus.close()


def _send_rounds(rounds: int, block: int, clouds: list, cmds: list) -> None:
    """Blocks of cloud pairs (20 ms apart) then command pairs (4 ms apart); each pair
    alternates which stream goes first, so neither always follows the idle gap."""
    for _ in range(rounds):
        for i in range(block):
            for send, pub, payload in clouds if i % 2 == 0 else clouds[::-1]:
                send(pub, payload)
                time.sleep(0.02)
        for i in range(block * 4 if cmds else 0):
            for send, pub, payload in cmds if i % 2 == 0 else cmds[::-1]:
                send(pub, payload)
                time.sleep(0.004)


def _drain_raw_newest(bus: Bus, key: str, handler: Any) -> None:
    """Raw newest-only delivery, as a zenoh-python user writes it: RingChannel(1) + a thread."""
    sub = bus.session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
    bus._entities.append(sub)

    def drain() -> None:
        while True:
            try:
                sample = sub.recv()
            except Exception:  # noqa: BLE001 - the subscriber was undeclared
                return
            handler(sample)
            del sample

    threading.Thread(target=drain, daemon=True, name="raw-drain").start()


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _codec_times(n_points: int, repeats: int = 50) -> dict[str, float]:
    cloud = _cloud(n_points)
    enc, dec = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        payload = codec.encode(cloud)
        t1 = time.perf_counter()
        codec.decode(payload, PointCloud)
        t2 = time.perf_counter()
        enc.append((t1 - t0) * 1e3)
        dec.append((t2 - t1) * 1e3)
    cmd = WheelCommand(left=0.1, right=0.2)
    cmd_t = []
    for _ in range(repeats * 10):
        t0 = time.perf_counter()
        codec.decode(codec.encode(cmd), WheelCommand)
        cmd_t.append((time.perf_counter() - t0) * 1e6)
    return {
        "cloud_bytes": len(payload),
        "cloud_encode_ms": statistics.median(enc),
        "cloud_decode_ms": statistics.median(dec),
        "cloud_encode_decode_ms": statistics.median([a + b for a, b in zip(enc, dec, strict=True)]),
        "cmd_encode_decode_us": statistics.median(cmd_t),
    }


def _ratio_interval(typed: list[float], raw: list[float], seed: int = 0, n: int = 2000) -> tuple[float, float]:
    """90 % bootstrap interval of median(typed) / median(raw)."""
    rng = np.random.default_rng(seed)
    a, b = np.asarray(typed), np.asarray(raw)
    if not len(a) or not len(b):
        return float("nan"), float("nan")
    ia = rng.integers(0, len(a), (n, len(a)))
    ib = rng.integers(0, len(b), (n, len(b)))
    ratios = np.median(a[ia], axis=1) / np.median(b[ib], axis=1)
    return float(np.percentile(ratios, 5)), float(np.percentile(ratios, 95))


def run_bench(n_points: int = 100_000, rounds: int = 20, block: int = 10, newest_only: bool = True) -> dict[str, Any]:
    """Measure; returns one flat dict (see module docstring)."""
    result: dict[str, Any] = {"n_points": n_points}
    result.update(_codec_times(n_points))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rconf = zenoh.Config()
    rconf.insert_json5("mode", '"router"')
    rconf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    rconf.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(rconf)
    lat: dict[str, list[float]] = {"cloud": [], "cloud_raw": [], "cloud_vs_one_copy": [], "cloud_raw_one_copy": [],
                                   "cmd": [], "cmd_raw": []}
    lock = threading.Lock()

    def note(kind: str, sent_ns: int) -> None:
        with lock:
            lat[kind].append((time.time_ns() - sent_ns) / 1e3)

    bus = Bus(BusSection(robot_id=ROBOT, connect=[endpoint]), "bench_sub", status=False)
    bus.subscribe(topics.LIDAR_POINTS, lambda m: note("cloud_vs_one_copy" if m.scan_index else "cloud", m.stamp_ns),
                  newest_only=newest_only)
    bus.subscribe(topics.CMD_WHEELS, lambda m: note("cmd", m.stamp_ns))
    raw_handler = lambda kind: (lambda s: note(kind, struct.unpack_from("<q", s.payload.to_bytes(), 0)[0]))  # noqa: E731
    one_copy = lambda s: note("cloud_raw_one_copy", struct.unpack_from("<q", payload_bytes(s.payload), 0)[0])  # noqa: E731
    for key, handler in ((RAW_CLOUD_KEY, raw_handler("cloud_raw")), (RAW_CLOUD_ONE_COPY_KEY, one_copy)):
        if newest_only:
            _drain_raw_newest(bus, key, handler)
        else:
            bus.subscribe_raw(key, handler)
    bus.subscribe_raw(RAW_CMD_KEY, raw_handler("cmd_raw"))
    ctx = mp.get_context("spawn")
    go, done = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_publisher_process, args=(endpoint, n_points, rounds, block, go, done))
    proc.start()
    try:
        time.sleep(1.5)  # let the publisher's session and declarations reach us
        go.set()
        done.wait(120)
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.kill()
        bus.close()
        router.close()
    # Drop each stream's first samples (connection warm-up).
    for kind, values in lat.items():
        del values[: min(3, len(values))]
        result[f"{kind}_latency_p50_us"] = _pct(values, 50)
        result[f"{kind}_latency_p99_us"] = _pct(values, 99)
        result[f"{kind}_received"] = len(values)
    result["cloud_raw_latency_p50_us"] = result.pop("cloud_raw_latency_p50_us")
    result["cloud_latency_ratio_vs_raw"] = result["cloud_latency_p50_us"] / result["cloud_raw_latency_p50_us"]
    result["cmd_latency_ratio_vs_raw"] = result["cmd_latency_p50_us"] / result["cmd_raw_latency_p50_us"]
    # The typed subscriber copies a shared-memory payload out in one pass (dlfo.runtime.bus.payload_bytes);
    # raw bytes received the same way isolate what the codec and validation cost.
    result["cloud_latency_ratio_vs_raw_one_copy"] = (
        result["cloud_vs_one_copy_latency_p50_us"] / result["cloud_raw_one_copy_latency_p50_us"])
    for kind in ("cloud", "cmd"):
        lo, hi = _ratio_interval(lat[kind], lat[kind + "_raw"])
        result[f"{kind}_latency_ratio_ci90_lo"], result[f"{kind}_latency_ratio_ci90_hi"] = lo, hi
    return result


if __name__ == "__main__":
    print(json.dumps(run_bench()))
