"""The demo's success checks are a pure function of the report; the report's typed form
reads a stored ``report.json`` back unchanged."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest

from dlfo.apps.demo import NO_HELDOUT_METRES, STARTS_DEG, evaluate_checks, heldout_metres, print_table
from dlfo.apps.report import DemoReport, write_report

#: A ``report.json`` as ``dlfo demo`` writes it (a ROS 2 run; config cut to its ``demo``
#: section and the paths to three points), with the checks the demo recorded.
FIXTURE = Path(__file__).parents[2] / "fixtures" / "demo_report.json"


def _track(rmse_m: float) -> dict:
    return {"rmse_pos_m": rmse_m, "rmse_yaw_rad": 0.01, "path": [[0.0, 0.0], [0.1, 0.0]],
            "ref_path": [[0.0, 0.0], [0.1, 0.01]], "model_version": "3"}


def passing_report() -> dict:
    runs = [{"start": list(s), "final_dist_m": 0.005, "final_yaw_deg": -1.0, "time_to_5cm_s": 3.0,
             "time_to_2cm_s": 5.0, "model_version": "3"} for s in STARTS_DEG]
    tracking = {kind: {"nominal": _track(0.20), "learned": _track(0.01), "oracle": _track(0.01)}
                for kind in ("circle", "lemniscate")}
    return {
        "config": {"demo": {"models": ["nominal", "learned", "oracle"]}},
        "tracking": tracking,
        "stabilization": {"learned": {"runs": runs}, "nominal": {"runs": copy.deepcopy(runs)}},
        "model": {"version": 3, "sha256": "0" * 64, "architecture": "f" * 64,
                  "metrics": {"heldout_pos_err_m": 0.02, "heldout_pos_err_nominal_m": 0.9},
                  "pushes": [1, 2, 3]},
    }


def test_all_pass() -> None:
    out = evaluate_checks(passing_report())
    assert out.passed is True
    assert out.failed_checks == []
    c = out.checks
    assert set(c) == {"completed", "circle_learned_over_nominal", "lemniscate_learned_over_nominal",
                      "stabilization_learned_dist_m", "stabilization_learned_yaw_deg", "heldout_pos_err_m"}
    assert c["circle_learned_over_nominal"].value == pytest.approx(0.05)
    assert c["circle_learned_over_nominal"].limit == 0.25
    assert c["stabilization_learned_yaw_deg"].value == pytest.approx(1.0)  # |yaw|
    assert c["heldout_pos_err_m"].value == pytest.approx(0.02)
    assert all(v.passed is True for v in c.values())
    assert evaluate_checks(DemoReport.model_validate(passing_report())) == out  # typed or as stored


@pytest.mark.parametrize("kind", ["circle", "lemniscate"])
def test_tracking_ratio_fails_above_a_quarter(kind: str) -> None:
    r = passing_report()
    r["tracking"][kind]["learned"]["rmse_pos_m"] = 0.06  # 0.3 of nominal: passed the old 0.5 bar
    out = evaluate_checks(r)
    assert out.failed_checks == [f"{kind}_learned_over_nominal"]
    assert out.checks[f"{kind}_learned_over_nominal"].value == pytest.approx(0.3)
    assert out.passed is False


def test_stabilisation_distance_and_yaw_fail_separately() -> None:
    r = passing_report()
    r["stabilization"]["learned"]["runs"][2]["final_dist_m"] = 0.025
    assert evaluate_checks(r).failed_checks == ["stabilization_learned_dist_m"]
    r = passing_report()
    r["stabilization"]["learned"]["runs"][4]["final_yaw_deg"] = -3.5
    out = evaluate_checks(r)
    assert out.failed_checks == ["stabilization_learned_yaw_deg"]
    assert out.checks["stabilization_learned_yaw_deg"].value == pytest.approx(3.5)


def test_nominal_stabilisation_does_not_count() -> None:
    r = passing_report()
    r["stabilization"]["nominal"]["runs"][0]["final_dist_m"] = 0.5
    assert evaluate_checks(r).passed is True


def test_heldout_error_fails_above_5cm() -> None:
    r = passing_report()
    r["model"]["metrics"]["heldout_pos_err_m"] = 0.051
    out = evaluate_checks(r)
    assert out.failed_checks == ["heldout_pos_err_m"]


def test_demo_error_fails() -> None:
    r = passing_report()
    r["error"] = "the learner published no model"
    out = evaluate_checks(r)
    assert out.failed_checks == ["completed"]
    assert "the learner published no model" in out.checks["completed"].reason
    assert out.checks["completed"].value == "the learner published no model"


def test_limits_come_from_the_report_config() -> None:
    r = passing_report()
    r["tracking"]["circle"]["learned"]["rmse_pos_m"] = 0.06
    r["config"]["demo"]["check_learned_over_nominal_max"] = 0.5
    r["config"]["demo"]["check_heldout_pos_err_m"] = 0.01
    out = evaluate_checks(r)
    assert out.failed_checks == ["heldout_pos_err_m"]
    assert out.checks["circle_learned_over_nominal"].limit == 0.5


def test_observation_loss_is_never_read_as_metres() -> None:
    r = passing_report()
    r["model"]["metrics"] = {"heldout_obs_loss": 0.001, "heldout_obs_loss_nominal": 0.01}  # no true states
    out = evaluate_checks(r)
    assert out.failed_checks == ["heldout_pos_err_m"]
    assert out.checks["heldout_pos_err_m"].value is None
    assert out.checks["heldout_pos_err_m"].reason == NO_HELDOUT_METRES


def test_heldout_metres_keys() -> None:
    assert heldout_metres({"heldout_pos_err_m": 0.02, "heldout_pos_err_nominal_m": 0.8}) == (0.02, 0.8)
    assert heldout_metres({"heldout_pos_err_m": 0.02}) == (0.02, None)
    # an observation loss is never read as metres, and no other name stands in for the metre figures
    assert heldout_metres({"heldout_obs_loss": 0.03, "heldout_obs_loss_nominal": 0.1}) == (None, None)
    assert heldout_metres({"heldout_score": 0.03, "heldout_error_nominal_m": 0.7, "heldout_error_m": 0.1}) == (None,
                                                                                                               None)
    assert heldout_metres({}) == (None, None)


def test_heldout_metres_reads_what_a_round_publishes() -> None:
    from dlfo.learning.rounds import HeldoutScores, RoundMetrics

    def published(unit: str) -> dict[str, float]:
        scores = HeldoutScores(unit=unit, candidate=0.02, nominal=0.8, published=0.05, trajectories=2)
        return RoundMetrics(heldout=scores, trajectories=5, train_trajectories=3, iterations=10, final_loss=1.0,
                            train_wall_s=2.0, intervals_with_pairs=90, intervals=100).published()

    assert heldout_metres(published("m")) == (0.02, 0.8)
    assert heldout_metres(published("observation_loss")) == (None, None)


def test_missing_data_fails_with_reasons() -> None:
    out = evaluate_checks({})
    assert out.passed is False
    assert set(out.failed_checks) == {"circle_learned_over_nominal", "lemniscate_learned_over_nominal",
                                      "stabilization_learned_dist_m", "stabilization_learned_yaw_deg",
                                      "heldout_pos_err_m"}
    assert out.checks["completed"].passed is True
    assert out.checks["heldout_pos_err_m"].reason == "no published model"
    assert "no learned and nominal circle tracking" in out.checks["circle_learned_over_nominal"].reason


def test_too_few_stabilisation_starts_fail() -> None:
    r = passing_report()
    del r["stabilization"]["learned"]["runs"][3:]
    out = evaluate_checks(r)
    assert out.failed_checks == ["stabilization_learned_dist_m", "stabilization_learned_yaw_deg"]
    assert "3 of 5" in out.checks["stabilization_learned_dist_m"].reason


def test_models_left_out_skip_their_checks() -> None:
    r = passing_report()
    r["config"]["demo"]["models"] = ["learned"]
    del r["tracking"]
    out = evaluate_checks(r)
    assert out.passed is True
    assert out.checks["circle_learned_over_nominal"].passed is None


def test_nan_values_fail() -> None:
    r = passing_report()
    r["model"]["metrics"]["heldout_pos_err_m"] = math.nan
    r["tracking"]["circle"]["learned"]["rmse_pos_m"] = math.nan
    assert set(evaluate_checks(r).failed_checks) == {"heldout_pos_err_m", "circle_learned_over_nominal"}


def test_table_prints_failures(capsys: pytest.CaptureFixture[str]) -> None:
    r = passing_report()
    r["model"]["metrics"] = {"heldout_obs_loss": 0.001}
    r.update(evaluate_checks(r).model_dump(mode="json"))
    print_table(r)
    out = capsys.readouterr().out
    assert "FAILED heldout_pos_err_m" in out
    assert NO_HELDOUT_METRES in out


def test_nan_stabilisation_fails_wherever_it_is() -> None:
    for i in (0, 4):
        r = passing_report()
        r["stabilization"]["learned"]["runs"][i]["final_dist_m"] = math.nan
        assert evaluate_checks(r).failed_checks == ["stabilization_learned_dist_m"]


def test_stored_report_round_trips_unchanged(tmp_path: Path) -> None:
    text = FIXTURE.read_text()
    stored = json.loads(text)
    report = DemoReport.model_validate(stored)
    assert report.model_dump(mode="json") == stored
    assert list(report.model_dump(mode="json")) == list(stored)  # the same key order
    assert json.dumps(report.model_dump(mode="json"), indent=2) + "\n" == text
    # typed access, units in the names
    assert report.tracking["circle"]["learned"].rmse_pos_m == stored["tracking"]["circle"]["learned"]["rmse_pos_m"]
    assert [r.start for r in report.stabilization["learned"].runs] == [list(s) for s in STARTS_DEG]
    assert report.wall_s.total == stored["wall_s"]["total"]
    assert report.learning.heldout_pos_err_2s_m.learned == stored["learning"]["heldout_pos_err_2s_m"]["learned"]
    write_report(tmp_path, report)  # what the demo writes: the same file
    assert json.loads((tmp_path / "report.json").read_text()) == stored


def test_checks_of_a_stored_report_are_the_recorded_ones() -> None:
    stored = json.loads(FIXTURE.read_text())
    out = evaluate_checks(DemoReport.model_validate(stored))
    assert out.model_dump(mode="json") == {k: stored[k] for k in ("checks", "failed_checks", "passed")}
    assert out.passed is True
    lemniscate = stored["tracking"]["lemniscate"]
    lemniscate["learned"]["rmse_pos_m"] = lemniscate["nominal"]["rmse_pos_m"]
    stored["model"]["metrics"]["heldout_pos_err_m"] = 0.2
    out = evaluate_checks(stored)
    assert out.failed_checks == ["lemniscate_learned_over_nominal", "heldout_pos_err_m"]
    assert out.checks["lemniscate_learned_over_nominal"].value == pytest.approx(1.0)


def test_report_keys_of_a_stopped_and_an_adaptation_run() -> None:
    stored = json.loads(FIXTURE.read_text())
    # a run that stopped while evaluating: no identifiable quantities, error before the recording
    stopped = {k: v for k, v in stored.items() if k not in ("tracking", "identifiable", "failed_checks", "passed")}
    stopped["error"] = "the closed loop stopped (no state for 20 s)"
    stopped = {k: stopped[k] for k in [*[k for k in stopped if k not in ("error", "recording")], "error", "recording"]}
    report = DemoReport.model_validate(stopped)
    assert report.tracking is None and report.passed is None
    assert report.model_dump(mode="json") == stopped
    assert list(report.model_dump(mode="json")) == list(stopped)
    # --scenario payload-change: the adaptation after the tracking
    phase = {"change": "payload added", "t_change_s": 30.0, "rmse_before_m": 0.01, "rmse_first_window_m": 0.04,
             "recover_s": 20.0, "rmse_adapted_m": 0.012, "detected_s": 4.0, "pushes": [3, 4], "swaps": [[38.0, "v4"]],
             "nominal_m": 0.03, "oracle_m": 0.01}
    adapted = dict(stored)
    adapted["adaptation"] = {"reference": "lemniscate", "phases": [phase], "series": {"t": [0.0], "err_m": [0.01]}}
    keys = list(stored)
    at = keys.index("tracking") + 1
    adapted = {k: adapted[k] for k in [*keys[:at], "adaptation", *keys[at:]]}
    report = DemoReport.model_validate(adapted)
    assert report.adaptation.phases[0].recover_s == 20.0
    assert report.model_dump(mode="json") == adapted and list(report.model_dump(mode="json")) == list(adapted)


def test_phases_not_run_have_no_keys() -> None:
    report = DemoReport(config={"demo": {}}, seed=1, versions={"python": "3"}, run_dir="out/x", scenario="default")
    report.wall_s.launch = 2.5
    assert report.model_dump(mode="json") == {"config": {"demo": {}}, "seed": 1, "versions": {"python": "3"},
                                              "wall_s": {"launch": 2.5}, "run_dir": "out/x",
                                              "scenario": "default", "checks": {}}
