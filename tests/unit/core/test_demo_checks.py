"""The demo's success checks are a pure function of the report dict."""

from __future__ import annotations

import copy
import math

import pytest

from dlfo.apps.demo import NO_HELDOUT_METRES, STARTS_DEG, evaluate_checks, heldout_metres, print_table


def passing_report() -> dict:
    runs = [{"start": list(s), "final_dist_m": 0.005, "final_yaw_deg": -1.0, "time_to_5cm_s": 3.0,
             "time_to_2cm_s": 5.0} for s in STARTS_DEG]
    tracking = {kind: {"nominal": {"rmse_pos_m": 0.20}, "learned": {"rmse_pos_m": 0.01},
                       "oracle": {"rmse_pos_m": 0.01}} for kind in ("circle", "lemniscate")}
    return {
        "config": {"demo": {"models": ["nominal", "learned", "oracle"]}},
        "tracking": tracking,
        "stabilization": {"learned": {"runs": runs}, "nominal": {"runs": copy.deepcopy(runs)}},
        "model": {"version": 3, "metrics": {"heldout_pos_err_m": 0.02, "heldout_pos_err_nominal_m": 0.9,
                                            "heldout_score": 0.02}},
    }


def test_all_pass() -> None:
    out = evaluate_checks(passing_report())
    assert out["passed"] is True
    assert out["failed_checks"] == []
    c = out["checks"]
    assert set(c) == {"completed", "circle_learned_over_nominal", "lemniscate_learned_over_nominal",
                      "stabilization_learned_dist_m", "stabilization_learned_yaw_deg", "heldout_pos_err_m"}
    assert c["circle_learned_over_nominal"]["value"] == pytest.approx(0.05)
    assert c["circle_learned_over_nominal"]["limit"] == 0.25
    assert c["stabilization_learned_yaw_deg"]["value"] == pytest.approx(1.0)  # |yaw|
    assert c["heldout_pos_err_m"]["value"] == pytest.approx(0.02)
    assert all(v["passed"] is True for v in c.values())


@pytest.mark.parametrize("kind", ["circle", "lemniscate"])
def test_tracking_ratio_fails_above_a_quarter(kind: str) -> None:
    r = passing_report()
    r["tracking"][kind]["learned"]["rmse_pos_m"] = 0.06  # 0.3 of nominal: passed the old 0.5 bar
    out = evaluate_checks(r)
    assert out["failed_checks"] == [f"{kind}_learned_over_nominal"]
    assert out["checks"][f"{kind}_learned_over_nominal"]["value"] == pytest.approx(0.3)
    assert out["passed"] is False


def test_stabilisation_distance_and_yaw_fail_separately() -> None:
    r = passing_report()
    r["stabilization"]["learned"]["runs"][2]["final_dist_m"] = 0.025
    assert evaluate_checks(r)["failed_checks"] == ["stabilization_learned_dist_m"]
    r = passing_report()
    r["stabilization"]["learned"]["runs"][4]["final_yaw_deg"] = -3.5
    out = evaluate_checks(r)
    assert out["failed_checks"] == ["stabilization_learned_yaw_deg"]
    assert out["checks"]["stabilization_learned_yaw_deg"]["value"] == pytest.approx(3.5)


def test_nominal_stabilisation_does_not_count() -> None:
    r = passing_report()
    r["stabilization"]["nominal"]["runs"][0]["final_dist_m"] = 0.5
    assert evaluate_checks(r)["passed"] is True


def test_heldout_error_fails_above_5cm() -> None:
    r = passing_report()
    r["model"]["metrics"]["heldout_pos_err_m"] = 0.051
    out = evaluate_checks(r)
    assert out["failed_checks"] == ["heldout_pos_err_m"]


def test_demo_error_fails() -> None:
    r = passing_report()
    r["error"] = "the learner published no model"
    out = evaluate_checks(r)
    assert out["failed_checks"] == ["completed"]
    assert "the learner published no model" in out["checks"]["completed"]["reason"]


def test_limits_come_from_the_report_config() -> None:
    r = passing_report()
    r["tracking"]["circle"]["learned"]["rmse_pos_m"] = 0.06
    r["config"]["demo"]["check_learned_over_nominal_max"] = 0.5
    r["config"]["demo"]["check_heldout_pos_err_m"] = 0.01
    out = evaluate_checks(r)
    assert out["failed_checks"] == ["heldout_pos_err_m"]
    assert out["checks"]["circle_learned_over_nominal"]["limit"] == 0.5


def test_observation_loss_is_never_read_as_metres() -> None:
    r = passing_report()
    r["model"]["metrics"] = {"heldout_score": 0.001, "heldout_score_nominal": 0.01}  # a loss, no true states
    out = evaluate_checks(r)
    assert out["failed_checks"] == ["heldout_pos_err_m"]
    assert out["checks"]["heldout_pos_err_m"]["value"] is None
    assert out["checks"]["heldout_pos_err_m"]["reason"] == NO_HELDOUT_METRES


def test_heldout_metres_keys() -> None:
    assert heldout_metres({"heldout_pos_err_m": 0.02, "heldout_pos_err_nominal_m": 0.8}) == (0.02, 0.8)
    # older learners: heldout_score is metres exactly when heldout_error_nominal_m came with it
    assert heldout_metres({"heldout_score": 0.03, "heldout_error_nominal_m": 0.7}) == (0.03, 0.7)
    assert heldout_metres({"heldout_score": 0.03, "heldout_score_nominal": 0.1}) == (None, None)
    assert heldout_metres({"heldout_pos_err_m": 0.02, "heldout_score": 5.0, "heldout_error_nominal_m": 0.7}) == (0.02, 0.7)
    assert heldout_metres({}) == (None, None)


def test_missing_data_fails_with_reasons() -> None:
    out = evaluate_checks({})
    assert out["passed"] is False
    assert set(out["failed_checks"]) == {"circle_learned_over_nominal", "lemniscate_learned_over_nominal",
                                         "stabilization_learned_dist_m", "stabilization_learned_yaw_deg",
                                         "heldout_pos_err_m"}
    assert out["checks"]["completed"]["passed"] is True
    assert out["checks"]["heldout_pos_err_m"]["reason"] == "no published model"
    assert "no learned and nominal circle tracking" in out["checks"]["circle_learned_over_nominal"]["reason"]


def test_too_few_stabilisation_starts_fail() -> None:
    r = passing_report()
    del r["stabilization"]["learned"]["runs"][3:]
    out = evaluate_checks(r)
    assert out["failed_checks"] == ["stabilization_learned_dist_m", "stabilization_learned_yaw_deg"]
    assert "3 of 5" in out["checks"]["stabilization_learned_dist_m"]["reason"]


def test_models_left_out_skip_their_checks() -> None:
    r = passing_report()
    r["config"]["demo"]["models"] = ["learned"]
    del r["tracking"]
    out = evaluate_checks(r)
    assert out["passed"] is True
    assert out["checks"]["circle_learned_over_nominal"]["passed"] is None


def test_nan_values_fail() -> None:
    r = passing_report()
    r["model"]["metrics"]["heldout_pos_err_m"] = math.nan
    r["tracking"]["circle"]["learned"]["rmse_pos_m"] = math.nan
    assert set(evaluate_checks(r)["failed_checks"]) == {"heldout_pos_err_m", "circle_learned_over_nominal"}


def test_table_prints_failures(capsys: pytest.CaptureFixture[str]) -> None:
    r = passing_report()
    r["model"]["metrics"] = {"heldout_score": 0.001}
    r.update(evaluate_checks(r))
    print_table(r)
    out = capsys.readouterr().out
    assert "FAILED heldout_pos_err_m" in out
    assert NO_HELDOUT_METRES in out


def test_nan_stabilisation_fails_wherever_it_is() -> None:
    for i in (0, 4):
        r = passing_report()
        r["stabilization"]["learned"]["runs"][i]["final_dist_m"] = math.nan
        assert evaluate_checks(r)["failed_checks"] == ["stabilization_learned_dist_m"]
