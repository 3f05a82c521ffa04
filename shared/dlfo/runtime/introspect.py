"""Introspection tools: ``dlfo topics``, ``dlfo echo``, ``dlfo hz``, ``dlfo status``."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from typing import Any

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.runtime.bus import Bus
from dlfo.wire import codec
from dlfo.wire.messages import Message, ServiceStatus
from dlfo.wire.topics import KEY_ROOT, topic_by_name


def _tool_bus(cfg: DlfoConfig, name: str) -> Bus:
    # Client mode: the router answers liveliness queries from its complete table.
    return Bus(cfg.bus, name, liveliness=False, status=False, mode="client")


def _key(cfg: DlfoConfig, topic: str) -> str:
    return topic if topic.startswith(KEY_ROOT + "/") else f"{KEY_ROOT}/{cfg.bus.robot_id}/{topic}"


def format_message(msg: Message) -> str:
    """A readable one-message dump: arrays as dtype, shape and their first rows."""
    lines = [f"--- {type(msg).__name__}"]
    for name in type(msg).model_fields:
        value = getattr(msg, name)
        if isinstance(value, np.ndarray):
            head = np.array2string(value[:3], precision=4, suppress_small=True).replace("\n", " ")
            lines.append(f"{name}: array {value.dtype.str} {value.shape} {head}{' ...' if len(value) > 3 else ''}")
        elif isinstance(value, Message):
            lines.append(f"{name}: {value.model_dump(mode='json')}")
        else:
            lines.append(f"{name}: {value}")
    return "\n".join(lines)


def topics(cfg: DlfoConfig, duration_s: float = 1.5) -> int:
    seen: dict[str, dict[str, Any]] = defaultdict(lambda: {"count": 0, "bytes": 0, "encoding": ""})
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        with lock:
            entry = seen[str(sample.key_expr)]
            entry["count"] += 1
            entry["bytes"] += len(sample.payload)
            entry["encoding"] = str(sample.encoding)

    with _tool_bus(cfg, "topics") as bus:
        bus.subscribe_raw(f"{KEY_ROOT}/**", on_sample)
        time.sleep(duration_s)
    print(f"{'key':48s} {'type':22s} {'rate_hz':>8s} {'kB/msg':>8s}")
    for key in sorted(seen):
        e = seen[key]
        try:
            type_name = codec.parse_encoding(e["encoding"])[0]
        except codec.DecodeError:
            type_name = "?" + e["encoding"]
        print(f"{key:48s} {type_name:22s} {e['count'] / duration_s:8.1f} {e['bytes'] / max(e['count'], 1) / 1e3:8.1f}")
    return 0


def echo(cfg: DlfoConfig, topic: str, count: int = 0, duration_s: float | None = None) -> int:
    t = topic_by_name(topic)
    done = threading.Event()
    n = [0]

    def on_msg(msg: Message) -> None:
        print(format_message(msg), flush=True)
        n[0] += 1
        if count and n[0] >= count:
            done.set()

    robot = topic.split("/")[1] if topic.startswith(KEY_ROOT + "/") else None
    with _tool_bus(cfg, "echo") as bus:
        bus.subscribe(t, on_msg, robot_id=robot, newest_only=False)
        done.wait(duration_s)
    return 0 if n[0] or not count else 1


def hz(cfg: DlfoConfig, topic: str, duration_s: float | None = None) -> int:
    key = _key(cfg, topic)
    stamps: list[float] = []
    lock = threading.Lock()

    def on_sample(_sample: Any) -> None:
        with lock:
            stamps.append(time.monotonic())

    start = time.monotonic()
    with _tool_bus(cfg, "hz") as bus:
        bus.subscribe_raw(key, on_sample)
        while duration_s is None or time.monotonic() - start < duration_s:
            time.sleep(1.0)
            with lock:
                recent = [s for s in stamps if time.monotonic() - s <= 2.0]
                stamps[:] = recent
            if len(recent) >= 2:
                gaps = np.diff(recent)
                print(f"{key}: {1.0 / gaps.mean():.2f} Hz  (min gap {gaps.min() * 1e3:.1f} ms, "
                      f"max {gaps.max() * 1e3:.1f} ms, n={len(recent)})", flush=True)
            else:
                print(f"{key}: no messages", flush=True)
    return 0


def _tokens(bus: Bus, kind: str, timeout_s: float) -> list[str]:
    found = []
    for reply in bus.session.liveliness().get(f"{KEY_ROOT}/*/{kind}/**", timeout=timeout_s):
        if reply.ok is not None:
            found.append(str(reply.ok.key_expr))
    return sorted(found)


def live_services(bus: Bus, timeout_s: float = 1.0) -> list[str]:
    """Liveliness keys (``dlfo/<robot>/alive/<service>``) of the services up right now."""
    return _tokens(bus, "alive", timeout_s)


def ready_services(bus: Bus, timeout_s: float = 1.0) -> list[str]:
    """Readiness keys (``dlfo/<robot>/ready/<service>``) of the services ready right now."""
    return _tokens(bus, "ready", timeout_s)


def _names(keys: list[str], robot_id: str) -> set[str]:
    return {k.split("/", 3)[3] for k in keys if k.count("/") >= 3 and k.split("/")[1] == robot_id}


def wait_ready(bus: Bus, services: list[str] | None = None, timeout_s: float = 60.0,
               poll_s: float = 0.3) -> set[str]:
    """Wait until the named services (default: every live one) of this robot are ready.

    Without names, every service seen alive during the wait counts (a liveliness query
    that times out under load returns only part of the table, so one answer is never
    trusted alone), and two polls in a row must agree. Returns the set of ready services;
    raises :class:`TimeoutError` naming those alive but not ready (or not up at all).
    """
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    seen: set[str] = set()
    agreed = 0
    while True:
        ready = _names(ready_services(bus, 1.0), bus.robot_id)
        if services is None:
            seen |= _names(live_services(bus, 1.0), bus.robot_id) - {bus.service}
        wanted = set(services) if services is not None else seen
        missing = wanted - ready
        agreed = agreed + 1 if not missing else 0
        if agreed >= 2 and (wanted or time.monotonic() - t0 > 2.0):
            return ready
        if time.monotonic() >= deadline:
            alive = _names(live_services(bus, 1.0), bus.robot_id)
            detail = ", ".join(f"{n} ({'alive, not ready' if n in alive else 'not up'})" for n in sorted(missing))
            raise TimeoutError(f"services not ready after {timeout_s:g} s: {detail}")
        time.sleep(poll_s)


def collect_status(cfg: DlfoConfig, duration_s: float = 1.5) -> tuple[list[str], dict[str, ServiceStatus]]:
    latest: dict[str, ServiceStatus] = {}

    def on_sample(sample: Any) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), ServiceStatus)
        except codec.DecodeError:
            return
        latest[f"{msg.robot_id}/{msg.service}"] = msg

    with _tool_bus(cfg, "status") as bus:
        bus.subscribe_raw(f"{KEY_ROOT}/*/status/*", on_sample)
        alive = live_services(bus)
        ready = set(ready_services(bus))
        time.sleep(duration_s)
    for key in alive:
        parts = key.split("/")
        st = latest.get(f"{parts[1]}/{parts[3] if len(parts) > 3 else '?'}")
        if st is not None:  # the token is the authority; the status may lag it
            st.ready = key.replace("/alive/", "/ready/") in ready
    return alive, latest


def status(cfg: DlfoConfig, duration_s: float = 1.5) -> int:
    alive, latest = collect_status(cfg, duration_s)
    if not alive:
        print("no live dlfo services")
        return 1
    print(f"{'robot/service':32s} {'pid':>7s} {'up_s':>8s} {'ready':>5s}  rates (Hz)")
    for key in alive:
        parts = key.split("/")
        ident = f"{parts[1]}/{parts[3] if len(parts) > 3 else '?'}"
        st = latest.get(ident)
        if st is None:
            print(f"{ident:32s} {'-':>7s} {'-':>8s} {'-':>5s}  (no status yet)")
            continue
        rates = ", ".join(f"{k}={v:.1f}" for k, v in sorted(st.rates_hz.items()) if v > 0) or "-"
        print(f"{ident:32s} {st.pid:7d} {st.uptime_s:8.1f} {'yes' if st.ready else 'no':>5s}  {rates}")
    return 0
