"""The benchmark runs and reports positive timings for every case."""

import math

from dlfo.control.bench import TorchMlpModel, run_bench
from dlfo.control.models import nominal_jackal_model


def test_run_bench_small():
    out = run_bench(n_steps=60, seed=1)
    for case in ("nominal", "nominal_tracking", "learned"):
        p50, p99 = out[f"step_ms_p50_{case}"], out[f"step_ms_p99_{case}"]
        assert math.isfinite(p50) and 0 < p50 <= p99
    assert out["learned_model"] == "mlp-standin"
    out2 = run_bench(learned_model=nominal_jackal_model(), n_steps=60)
    assert out2["learned_model"] == "nominal"


def test_mlp_standin_terms_are_well_posed():
    import numpy as np

    T = TorchMlpModel(seed=3).terms(np.zeros(3), np.eye(3), np.zeros(6))
    assert np.linalg.eigvalsh(T.M).min() > 0 and np.linalg.eigvalsh(T.D).min() > 0
    assert T.g.shape == (6, 2) and T.dV_dp.shape == (3,) and T.dV_dR.shape == (3, 3)
