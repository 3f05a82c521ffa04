"""The demo's account of where its time goes (report.json ``timing``) and what its
evaluation needs from the simulator."""

from __future__ import annotations

import argparse
import json
import time

from dlfo.apps.demo import Timeline, needs_clouds
from dlfo.apps.report import DemoReport
from dlfo.config import load_config
from dlfo.wire import messages as m


class FakeLauncher:
    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}  # nothing runs before the launch

    def cpu_seconds(self) -> dict[str, float]:
        return dict(self.cpu)


class FakeExperiment:
    def __init__(self) -> None:
        self.statuses: dict[str, m.ServiceStatus] = {}

    def sim_stages(self, **stage_s: float) -> None:
        self.statuses["sim_robot"] = m.ServiceStatus(service="sim_robot", state="running", ready=True, pid=1,
                                                     uptime_s=1.0, info={"stage_s": stage_s})


def test_each_stretch_holds_what_happened_since_the_last_mark() -> None:
    launcher, ex = FakeLauncher(), FakeExperiment()
    tl = Timeline(launcher)  # type: ignore[arg-type]
    time.sleep(0.05)
    launcher.cpu.update(registration=1.0, sim_robot=2.0)
    tl.mark("launch")  # no experiment yet: no simulator figures
    tl.ex = ex  # type: ignore[assignment]
    ex.sim_stages(physics=1.0, lidar=4.0)
    launcher.cpu.update(registration=6.0, sim_robot=3.5)
    tl.mark("collect")
    ex.sim_stages(physics=1.5, lidar=4.0)
    launcher.cpu.update(registration=6.5, controller=0.25)  # a process that appeared meanwhile
    tl.mark("evaluate_learned")
    launch, collect, evaluate = tl.segments
    assert launch.wall_s >= 0.05 and launch.sim_s == {}
    assert launch.cpu_s["registration"] == 1.0 and "demo" in launch.cpu_s
    assert collect.cpu_s["registration"] == 5.0 and collect.cpu_s["sim_robot"] == 1.5
    assert collect.sim_s == {"physics": 1.0, "lidar": 4.0}  # since the start: nothing before
    assert evaluate.sim_s == {"physics": 0.5, "lidar": 0.0}
    assert evaluate.cpu_s["controller"] == 0.25 and evaluate.cpu_s["registration"] == 0.5
    report = DemoReport(timing=tl.segments)
    again = DemoReport.model_validate(json.loads(json.dumps(report.model_dump(mode="json"))))
    assert [s.name for s in again.timing] == ["launch", "collect", "evaluate_learned"]


def test_the_evaluation_casts_clouds_only_when_something_reads_them() -> None:
    cfg = load_config(None, [])
    assert not needs_clouds(cfg, argparse.Namespace(record_clouds=False))
    assert needs_clouds(cfg, argparse.Namespace(record_clouds=True))
    assert needs_clouds(load_config(None, ["controller.state_source=lidar_odom"]), argparse.Namespace())
