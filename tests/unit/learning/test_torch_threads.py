"""Training threads: ``learner.threads``, capped by ``OMP_NUM_THREADS``."""

from __future__ import annotations

import pytest

from dlfo.learning.train import torch_threads


@pytest.mark.parametrize(("env", "configured", "expected"), [
    (None, 2, 2), ("1", 2, 1), ("4", 2, 2), ("0", 3, 3), ("many", 2, 2), ("", 2, 2)])
def test_omp_num_threads_caps_the_configured_threads(monkeypatch, env, configured, expected):
    if env is None:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OMP_NUM_THREADS", env)
    assert torch_threads(configured) == expected
