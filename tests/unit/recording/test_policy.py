"""Recording policy: rule precedence, decimation and phases (no bus)."""

from __future__ import annotations

import pytest

from dlfo.config import load_config
from dlfo.config.sections import PhaseRules, RecordRule
from dlfo.recording.mcaplog import RecordPolicy

POINTS, SCAN, CMD = "dlfo/r/lidar/points", "dlfo/r/lidar/scan", "dlfo/r/cmd/wheels"


def test_builtin_rules_store_each_sweep_once():
    p = RecordPolicy()
    assert p.rule(POINTS) == ("all", "off")  # raw sweeps: the payload only
    assert p.rule(SCAN) == ("off", "all")  # filtered scans: the Foxglove cloud only
    assert p.rule(CMD) == ("all", "all")
    p.set_phase("evaluate")
    assert p.rule(POINTS) == ("off", "off")
    assert p.rule(SCAN) == ("off", 20)
    assert p.rule(CMD) == ("all", "all")


def test_precedence_phase_topic_over_class_over_topic():
    p = RecordPolicy(classes={"command": RecordRule(view="off")},
                     rules={"cmd/wheels": RecordRule(payload=2)},
                     phases={"evaluate": PhaseRules(classes={"command": RecordRule(payload="off")},
                                                    topics={"cmd/wheels": RecordRule(view=3)})},
                     builtin=False)
    assert p.rule(CMD) == (2, "off")  # topic rule for the payload, class rule for the view
    p.set_phase("evaluate")
    assert p.rule(CMD) == ("off", 3)  # phase class beats topic; phase topic beats all
    p.set_phase("collect")  # a phase without rules: the base rules
    assert p.rule(CMD) == (2, "off")


def test_configured_field_wins_over_builtin_and_keeps_the_other_field():
    cfg = load_config(None, ["recorder.rules.lidar/scan.view=3",
                             "recorder.phases.evaluate.topics.lidar/points.payload=all"])
    p = RecordPolicy.from_config(cfg.recorder)
    assert p.rule(SCAN) == ("off", 3)  # the built-in payload rule still applies
    p.set_phase("evaluate")
    assert p.rule(POINTS) == ("all", "off")
    assert p.rule(SCAN) == ("off", 20)  # built-in phase rule over the base topic rule


def test_every_kth_keeps_the_first_of_each_k():
    p = RecordPolicy(builtin=False)
    kept = [i for i in range(10) if p.keep(CMD, "payload", 4)]
    assert kept == [0, 4, 8]
    assert not any(p.keep(CMD, "view", "off") for _ in range(3))
    assert all(p.keep(CMD, "view", "all") for _ in range(3))


@pytest.mark.parametrize("bad", ["recorder.rules.cmd/wheels.payload=0", "recorder.rules.cmd/wheels.view=some",
                                 "recorder.rules.cmd/wheels.everything=all", "recorder.time_base=gps"])
def test_bad_rules_are_refused_with_the_key(bad):
    from dlfo.config import ConfigError

    with pytest.raises(ConfigError, match="recorder"):
        load_config(None, [bad])
