"""The benchmark runs and reports timings for every case, each computed from the timed
steps of that case (checked on a fake clock)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dlfo.control import bench
from dlfo.control.bench import WARMUP_STEPS, TorchMlpModel, run_bench
from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.models import nominal_control_model


def test_run_bench_small():
    out = run_bench(n_steps=60, seed=1)
    for case in ("nominal", "nominal_tracking", "learned"):
        for q in ("p50", "p99"):
            value = out[f"step_ms_{q}_{case}"]
            assert isinstance(value, float) and math.isfinite(value) and value > 0, (case, q)
    assert math.isfinite(out["terms_ms_p50_learned"]) and out["terms_ms_p50_learned"] > 0
    assert out["learned_model"] == "mlp-standin" and out["n_steps"] == 60
    out2 = run_bench(learned_model=nominal_control_model(), n_steps=60)
    assert out2["learned_model"] == "nominal"


class _Clock:
    """A perf_counter that only moves when the test says so [s]."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_figures_are_the_timed_steps_and_a_slow_model_shows_in_them(monkeypatch):
    """On a fake clock, timed step i of every case takes (i + 1) ms (a warm-up step 1 s, so
    counting one in shows), and each terms() call of the learned model 10 ms more. The
    figures must be exactly the percentiles of those samples."""
    clock = _Clock()
    monkeypatch.setattr(bench, "time", SimpleNamespace(perf_counter=clock))

    class TimedController(IdaPbcController):
        def __init__(self, model, *args, **kwargs):
            super().__init__(model, *args, **kwargs)
            self.calls = 0

        def compute(self, *args, **kwargs):
            k, self.calls = self.calls, self.calls + 1
            clock.now += 1.0 if k < WARMUP_STEPS else (k - WARMUP_STEPS + 1) * 1e-3
            return super().compute(*args, **kwargs)

    class SlowModel:
        version = "slow"

        def __init__(self):
            self.inner, self.calls = nominal_control_model(), 0

        def terms(self, p, R, zeta):
            self.calls += 1
            clock.now += 10e-3
            return self.inner.terms(p, R, zeta)

    monkeypatch.setattr(bench, "IdaPbcController", TimedController)
    slow, n = SlowModel(), 60
    out = run_bench(learned_model=slow, n_steps=n, seed=2)
    steps = np.arange(1, n + 1, dtype=float)                                # [ms]
    for case, extra in (("nominal", 0.0), ("nominal_tracking", 0.0), ("learned", 10.0)):
        for q in (50, 99):
            assert out[f"step_ms_p{q}_{case}"] == pytest.approx(
                float(np.percentile(steps + extra, q)), rel=1e-9), (case, q)
    assert out["terms_ms_p50_learned"] == pytest.approx(10.0, rel=1e-9)
    # every warm-up and timed step of the learned case and every timed terms() call, once
    assert slow.calls == WARMUP_STEPS + n + n
    assert out["learned_model"] == "slow" and out["n_steps"] == n


def test_mlp_standin_terms_are_well_posed():
    T = TorchMlpModel(seed=3).terms(np.zeros(3), np.eye(3), np.zeros(6))
    assert np.linalg.eigvalsh(T.M).min() > 0 and np.linalg.eigvalsh(T.D).min() > 0
    assert T.g.shape == (6, 2) and T.dV_dp.shape == (3,) and T.dV_dR.shape == (3, 3)
