"""The benchmark runs and returns one flat dict with the headline keys."""

from __future__ import annotations

import math

from dlfo.registration import DEFAULT_METHOD
from dlfo.registration.bench import run_bench

HEADLINE = (
    "pair_ms_p50",
    "pair_ms_p99",
    "prepare_ms_p50",
    "register_ms_p50",
    "filter_ms_p50",
    "corr_ms_p50",
    "trans_err_cm_p95",
    "rot_err_deg_p95",
    "corr_inlier_ratio",
    "corr_speed_bias_pct",
    "fgr_pair_ms_p50",
)


def test_run_bench_small():
    res = run_bench(
        n_drives=1,
        steps_per_drive=2,
        methods=(DEFAULT_METHOD, "fgr"),
        m_corr=64,
        include_kiss_icp=False,
    )
    for k in HEADLINE:
        assert k in res and isinstance(res[k], float) and math.isfinite(res[k]), k
    assert all(isinstance(v, (int, float, str)) for v in res.values())
    assert res["trans_err_cm_p95"] < 1.0 and res["corr_inlier_ratio"] > 0.9
    assert res[f"{DEFAULT_METHOD}_32x1024_pairs"] == 2
    # the pair is its two stages: prepare + register (medians of sums, so not exactly)
    for key in (f"{DEFAULT_METHOD}_16x1024", f"{DEFAULT_METHOD}_32x1024", "fgr_16x1024"):
        stages = res[f"{key}_prepare_ms_p50"] + res[f"{key}_register_ms_p50"]
        assert 0.0 < res[f"{key}_prepare_ms_p50"] < res[f"{key}_pair_ms_p50"] * 1.5
        assert 0.5 * stages < res[f"{key}_pair_ms_p50"] < 1.5 * stages
