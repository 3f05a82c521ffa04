"""The payload-change scenario's figures and checks, from known error series."""

from __future__ import annotations

import numpy as np

from dlfo.apps.adapt import recovery_s, rmse
from dlfo.apps.demo import adaptation_checks, evaluate_checks
from dlfo.apps.report import AdaptationPhase, AdaptationResult, DemoReport, write_report

DT = 0.05


def _series():
    """1 cm before a change at 30 s, 5 cm for 8 s after it, falling to 1.2 cm by 40 s."""
    t = np.arange(0, 100, DT)
    err = np.full_like(t, 0.01)
    err[(t >= 30) & (t < 38)] = 0.05
    ramp = (t >= 38) & (t < 40)
    err[ramp] = np.linspace(0.05, 0.012, ramp.sum())
    err[t >= 40] = 0.012
    return t, err


def test_rmse_and_recovery_of_a_known_series():
    t, err = _series()
    assert abs(rmse(t, err, 10, 30) - 0.01) < 1e-12
    assert np.isnan(rmse(t, err, 200, 300))
    # back within 1.5 x 1 cm once the 10 s window holds little of the 5 cm stretch
    rec = recovery_s(t, err, 30.0, 100.0, 10.0, 0.015)
    w = 10.0
    assert rec is not None and 15.0 < rec < 25.0
    assert rmse(t, err, 30 + rec - w, 30 + rec) <= 0.015
    assert rmse(t, err, 30 + rec - w - DT, 30 + rec - DT) > 0.015  # the first such window
    assert recovery_s(t, err, 30.0, 100.0, 10.0, 0.005) is None  # never below 0.5 cm


def _phase(change, recover, adapted, oracle):
    return AdaptationPhase(change=change, t_change_s=30.0, rmse_before_m=0.01, rmse_first_window_m=0.04,
                           recover_s=recover, rmse_adapted_m=adapted, detected_s=4.0, pushes=[5, 6],
                           swaps=[[38.0, "v6"]], nominal_m=0.03, oracle_m=oracle)


def test_the_checks_pass_and_fail_on_recovery_time_and_the_oracle_ratio():
    ad = AdaptationResult(reference="lemniscate", phases=[_phase("payload added", 20.0, 0.012, 0.010),
                                                          _phase("payload removed", None, 0.02, 0.010)],
                          series={"t": [0.0], "err_m": [0.0]})
    out = adaptation_checks(ad, {})
    assert out["adapt_added_recover_s"].passed and out["adapt_added_recover_s"].value == 20.0
    assert out["adapt_added_over_oracle"].passed and abs(out["adapt_added_over_oracle"].value - 1.2) < 1e-9
    assert out["adapt_removed_recover_s"].passed is False and "never came back" in out["adapt_removed_recover_s"].reason
    assert out["adapt_removed_over_oracle"].passed is False  # 2.0 x the oracle
    strict = adaptation_checks(ad, {"check_recover_s": 15.0, "check_adapted_over_oracle_max": 1.1})
    assert strict["adapt_added_recover_s"].passed is False and strict["adapt_added_over_oracle"].passed is False


def test_the_report_tabulates_and_plots_the_adaptation(tmp_path):
    t, err = _series()
    ad = AdaptationResult(reference="lemniscate", phases=[_phase("payload added", 20.0, 0.012, 0.010)],
                          series={"t": t[::4].tolist(), "err_m": err[::4].tolist()})
    report = DemoReport(scenario="payload-change", adaptation=ad)
    report.checks = evaluate_checks(report).checks
    write_report(tmp_path, report)
    md = (tmp_path / "report.md").read_text()
    assert "Adaptation while tracking (lemniscate" in md
    row = "| payload added | 30.0 s | 1.00 cm | 4.00 cm | 20.0 s | 1.20 cm | 3.00 cm | 1.00 cm | 4.0 s | 2 | v6 |"
    assert row in md
    assert "adapt_added_recover_s" in md
    assert (tmp_path / "adaptation.png").stat().st_size > 10_000


def test_bench_adapt_aggregates_the_runs_worst_and_means():
    from dlfo.apps.bench_adapt import aggregate

    def run(rec_add, rec_rm, adapted, oracle=0.01, detected=4.0):
        phases = [_phase("payload added", rec_add, adapted, oracle).model_dump(),
                  _phase("payload removed", rec_rm, adapted / 2, oracle).model_dump()]
        for p in phases:
            p["detected_s"] = detected
        return {"report": {"adaptation": {"reference": "lemniscate", "phases": phases, "series": {}}}, "wall_s": 300.0}

    out = aggregate([run(20.0, 30.0, 0.012), run(35.0, 25.0, 0.014)])
    assert out["runs"] == 2
    assert out["recover_s_max"] == 35.0
    assert abs(out["rmse_before_cm"] - 1.0) < 1e-9 and abs(out["rmse_after_change_cm"] - 4.0) < 1e-9
    assert abs(out["rmse_adapted_cm_max"] - 1.4) < 1e-9 and abs(out["adapted_over_before_max"] - 1.4) < 1e-9
    assert abs(out["oracle_with_payload_cm"] - 1.0) < 1e-9 and out["detected_s_max"] == 4.0
    # a change that never recovered, or a run without the scenario, leaves no maximum to claim
    assert aggregate([run(20.0, None, 0.012)])["recover_s_max"] is None
    missing = aggregate([{"report": None, "wall_s": 10.0}])
    assert missing["runs_passed"] == 0 and missing["recover_s_max"] is None
