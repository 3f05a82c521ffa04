"""The demo's evaluation is data (``demo.evaluation``): the default is the demo's scenario,
a config file plans other starts and references, and wrong keys are named."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from dlfo.apps.demo import evaluate_checks, plan_evaluation, print_table
from dlfo.config import ConfigError, load_config
from tests.unit.core.test_demo_checks import _track, passing_report

#: The demo's scenario (x [m], y [m], yaw [deg] starts, 30 s each at the 0.05 s control period).
DEFAULT_STARTS = [(-5.0, -5.0, 60.0), (-5.0, 5.0, 45.0), (5.0, -5.0, -120.0), (5.0, -5.0, 120.0), (6.0, 0.0, 90.0)]


def test_the_default_plan_is_the_demo_s_scenario() -> None:
    cfg = load_config()
    assert cfg.sim.physics.control_period_s == 0.05
    plan = plan_evaluation(cfg)
    assert [s.start_deg for s in plan.stabilization] == DEFAULT_STARTS
    assert [s.start for s in plan.stabilization] == [(x, y, math.radians(w)) for x, y, w in DEFAULT_STARTS]
    assert [s.steps for s in plan.stabilization] == [600] * 5
    assert list(plan.tracking) == ["circle", "lemniscate"]
    circle, lem = plan.tracking["circle"], plan.tracking["lemniscate"]
    assert (circle.message.kind, circle.message.params, circle.steps, circle.settle_s) == (
        "circle", {"radius_m": 2.0, "period_s": 20.0}, 800, 20.0)
    assert (lem.message.kind, lem.message.params, lem.steps, lem.settle_s) == (
        "lemniscate", {"a_m": 2.0, "period_s": 30.0}, 1200, 30.0)
    np.testing.assert_allclose(circle.start, (0.0, -2.0, 0.0), atol=1e-12)  # on the circle, heading +x
    np.testing.assert_allclose(lem.start, (0.0, 0.0, math.atan2(1.0, 1.0)), atol=1e-12)
    assert np.asarray(circle.message.samples).shape == (81, 4)  # one period every 0.25 s
    assert np.asarray(lem.message.samples).shape == (121, 4)
    assert plan.adaptation == "lemniscate"


def test_a_config_file_plans_exactly_its_experiments(tmp_path: Path) -> None:
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump({"demo": {"evaluation": {
        "stabilization": {"starts": [[1.0, 2.0, 30.0], [-3.0, 0.5, -90.0]], "duration_s": 12.0},
        "tracking": {"big_circle": {"kind": "circle", "radius_m": 3.0, "period_s": 25.0, "center": [1.0, -1.0],
                                    "duration_s": 60.0, "settle_s": 10.0}},
    }}}))
    plan = plan_evaluation(load_config(path))
    assert [(s.start_deg, s.steps) for s in plan.stabilization] == [((1.0, 2.0, 30.0), 240), ((-3.0, 0.5, -90.0), 240)]
    assert list(plan.tracking) == ["big_circle"]
    tp = plan.tracking["big_circle"]
    assert (tp.message.kind, tp.steps, tp.settle_s) == ("circle", 1200, 10.0)
    assert tp.message.params == {"radius_m": 3.0, "period_s": 25.0, "cx": 1.0, "cy": -1.0}
    np.testing.assert_allclose(tp.start, (1.0, -4.0, 0.0), atol=1e-12)  # the circle's pose at t = 0
    np.testing.assert_allclose(tp.ref.sample(25.0 / 4).p[:2], (4.0, -1.0), atol=1e-12)
    assert plan.adaptation == "big_circle"  # no lemniscate: the only reference


@pytest.mark.parametrize("evaluation, fragment", [
    ({"tracking": {"c": {"kind": "circle", "radius": 3.0}}}, "unknown key 'demo.evaluation.tracking.c.radius'"),
    ({"stabilisation": {"starts": [[0, 1, 2]]}}, "unknown key 'demo.evaluation.stabilisation'"),
    ({"stabilization": {"starts": [[0, 1, 2]], "duration": 5}}, "unknown key 'demo.evaluation.stabilization.duration'"),
    ({"tracking": {"c": {"radius_m": 3.0}}}, "'demo.evaluation.tracking.c.kind'"),
    ({"tracking": {"c": {"kind": "pose"}}}, "'demo.evaluation.tracking.c.kind'"),
    ({"tracking": {"c": {"kind": "circle", "period_s": 20.0, "settle_s": 40.0}}}, "'demo.evaluation.tracking.c'"),
    ({"stabilization": {"starts": [[0, 1]]}}, "'demo.evaluation.stabilization.starts.0.2'"),
    ({"stabilization": {"starts": []}}, "'demo.evaluation.stabilization.starts'"),
    ({"adaptation_reference": "square"}, "adaptation_reference 'square' is not a tracked reference"),
])
def test_wrong_keys_are_named(evaluation: dict, fragment: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"demo": {"evaluation": evaluation}}))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert fragment in str(exc.value)


def _custom_report() -> dict:
    r = passing_report()
    r["config"]["demo"]["evaluation"] = {"stabilization": {"starts": [[1.0, 2.0, 30.0], [-3.0, 0.5, -90.0]]},
                                         "tracking": {"big_circle": {"kind": "circle"}}}
    r["tracking"] = {"big_circle": {"nominal": _track(0.20), "learned": _track(0.01)}}
    r["stabilization"]["learned"]["runs"] = r["stabilization"]["learned"]["runs"][:2]
    return r


def test_the_checks_follow_the_run_s_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    out = evaluate_checks(_custom_report())
    assert out.passed is True
    assert set(out.checks) == {"completed", "big_circle_learned_over_nominal", "stabilization_learned_dist_m",
                               "stabilization_learned_yaw_deg", "heldout_pos_err_m"}
    r = _custom_report()
    r["stabilization"]["learned"]["runs"] = r["stabilization"]["learned"]["runs"][:1]
    assert evaluate_checks(r).checks["stabilization_learned_dist_m"].reason == \
        "1 of 2 learned stabilisation runs in the report"
    print_table(_custom_report())
    assert "big_circle position RMSE [cm]" in capsys.readouterr().out


def test_a_report_without_a_scenario_is_checked_on_the_default_one() -> None:
    out = evaluate_checks(passing_report())  # config.demo has no evaluation: circle and lemniscate
    assert {"circle_learned_over_nominal", "lemniscate_learned_over_nominal"} <= set(out.checks)


def test_the_bench_reads_the_run_s_references() -> None:
    from dlfo.apps.bench_demo import run_summary

    assert run_summary(_custom_report())["learned_over_nominal"] == pytest.approx(0.05)
