"""Registration keeps up in the run phases that ask for it (``registration.keep_up_phases``):
however lossless it is otherwise, only the newest scans wait there, de-skewed once."""

from __future__ import annotations

from collections import Counter

import numpy as np

from dlfo.config import load_config
from dlfo.wire import messages as m
from dlfo_services.registration.main import RegistrationService


class _Bus:
    """What the service needs of a bus, recorded."""

    def __init__(self) -> None:
        self.handlers: dict[str, object] = {}
        self.counters: Counter[str] = Counter()
        self.info: dict[str, object] = {}

    def subscribe(self, topic, callback, **_kw):
        self.handlers[topic.name] = callback

    def publisher(self, topic):
        return None

    def count(self, code: str, n: int = 1) -> None:
        self.counters[code] += n


def _scan(k: int) -> m.Scan:
    return m.Scan(stamp_ns=k * 50_000_000, seq=k, points=np.zeros((10, 3), np.float32))


def test_in_a_keep_up_phase_only_the_newest_scans_wait_and_the_deskew_is_single():
    cfg = load_config(None, ["registration.lossless=true", "registration.queue_size=3"])
    bus = _Bus()
    svc = RegistrationService(bus, cfg)
    assert svc.stage.deskew == "refine"
    for k in range(10):
        svc._on_scan(_scan(k))
    assert svc.scans.qsize() == 10 and bus.counters["dropped_pairs"] == 0  # lossless: every scan waits
    bus.handlers["run/phase"](m.RunPhase(phase="adapt"))
    assert svc.keeping_up and svc.stage.deskew == "constant_velocity" and bus.info["keeping_up"] is True
    svc._on_scan(_scan(10))
    waiting = [svc.scans.get_nowait().seq for _ in range(svc.scans.qsize())]
    assert waiting == [8, 9, 10] and bus.counters["dropped_pairs"] == 8  # the newest queue_size
    bus.handlers["run/phase"](m.RunPhase(phase="collect"))
    assert not svc.keeping_up and svc.stage.deskew == "refine"
    for k in range(11, 16):
        svc._on_scan(_scan(k))
    assert svc.scans.qsize() == 5  # lossless again
