"""Both sides of the learner's worker boundary: the typed round request and result, the
metric names they publish, and what a round computes once."""

from __future__ import annotations

import math
import pickle
from types import SimpleNamespace

import numpy as np
import pytest

from dlfo.learning import metrics as names
from dlfo.learning.rounds import (
    Candidate,
    DataSeen,
    Diagnostic,
    HeldoutScores,
    RoundMetrics,
    RoundRequest,
    RoundResult,
    WorkerMemory,
)


def _metrics(unit: str = "m", published: float | None = 0.05) -> RoundMetrics:
    return RoundMetrics(heldout=HeldoutScores(unit=unit, candidate=0.02, nominal=0.4, published=published,
                                              trajectories=2),
                        trajectories=5, train_trajectories=3, iterations=40, final_loss=float("nan"),
                        train_wall_s=1.5, intervals_with_pairs=95, intervals=100)


def _result(accept: bool = True, unit: str = "m") -> RoundResult:
    cand = Candidate(accept=accept, reasons=[] if accept else ["too weak"], usable_for_warm_start=True,
                     blob=bytes(range(256)) * 3, sha256="a" * 64, architecture="f" * 16, metrics=_metrics(unit),
                     window=(10, 2**62), round_wall_s=3.0)
    return RoundResult(diagnostics=[Diagnostic(code=names.DIAG_MIXED_DT, detail="two dt", level="warn")],
                       seen=DataSeen(trajectories=6, pairs=100, left_out=1), candidate=cand,
                       memory=WorkerMemory(pid=7, rss_mb=300.5, peak_mb=None))


def test_a_round_result_round_trips_through_the_transport():
    res = _result()
    text = res.to_wire()
    assert isinstance(text, str)
    back = RoundResult.from_wire(text)
    assert back.to_wire() == text  # (NaN != NaN: compared as text)
    assert back.candidate is not None and back.candidate.blob == res.candidate.blob
    assert back.candidate.window == (10, 2**62)
    assert math.isnan(back.candidate.metrics.final_loss)  # non-finite floats survive
    assert back.memory == WorkerMemory(pid=7, rss_mb=300.5, peak_mb=None)
    assert back.trained and not RoundResult().trained


def test_a_round_request_round_trips_and_pickles_as_text_only():
    req = RoundRequest(config={"seed": 3, "learner": {"held_out": 2}}, snapshot="/tmp/s.bin", min_trajectories=5,
                       start_blob=b"\x00\x01weights", published_blob=None, iterations=60, held_out=2)
    text = req.to_wire()
    assert RoundRequest.from_wire(text) == req
    # what crosses the pipe unpickles as a str: no class of ours is reconstructed from it
    assert b"dlfo" not in pickle.dumps(text)


@pytest.mark.parametrize("edit, named", [
    (lambda d: d["candidate"]["metrics"].pop("train_wall_s"), "candidate.metrics.train_wall_s"),
    (lambda d: d["candidate"]["metrics"].update(train_wall=1.0), "candidate.metrics.train_wall"),
    (lambda d: d["candidate"]["metrics"]["heldout"].update(unit="cm"), "candidate.metrics.heldout.unit"),
    (lambda d: d["seen"].update(trajectories="six"), "seen.trajectories"),
])
def test_a_drifted_result_is_refused_naming_the_field(edit, named):
    import json

    d = json.loads(_result().to_wire())
    edit(d)
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        RoundResult.from_wire(json.dumps(d))


def test_published_metrics_carry_each_name_once():
    pub = _metrics().published()
    assert set(pub) <= names.PUBLISHED
    assert pub[names.HELDOUT_POS_ERR_M] == 0.02 and pub[names.HELDOUT_POS_ERR_NOMINAL_M] == 0.4
    assert pub[names.HELDOUT_POS_ERR_PUBLISHED_M] == 0.05 and pub[names.HELDOUT_TRAJECTORIES] == 2.0
    assert all(isinstance(v, float) for v in pub.values())
    loss = _metrics("observation_loss", published=None).published()
    assert names.HELDOUT_OBS_LOSS in loss and names.HELDOUT_POS_ERR_M not in loss
    assert names.HELDOUT_OBS_LOSS_PUBLISHED not in loss


def test_a_missing_or_renamed_metric_is_an_error_naming_it():
    good = _metrics().published()
    renamed = {("heldout_score" if k == names.HELDOUT_POS_ERR_M else k): v for k, v in good.items()}
    with pytest.raises(ValueError, match="unknown metric.*heldout_score"):
        names.check_published(renamed)
    without = {k: v for k, v in good.items() if k != names.HELDOUT_POS_ERR_NOMINAL_M}
    with pytest.raises(ValueError, match="missing metric.*heldout_pos_err_nominal_m"):
        names.check_published(without)
    with pytest.raises(ValueError, match="missing metric.*final_loss"):
        names.check_published({k: v for k, v in good.items() if k != names.FINAL_LOSS})
    with pytest.raises(ValueError, match="2 units"):
        names.check_published({**good, names.HELDOUT_OBS_LOSS: 1.0})


class _Bus:
    def __init__(self) -> None:
        self.info: dict = {}
        self.diagnostics: list[tuple[str, str, str]] = []

    def diagnostic(self, code: str, detail: str, level: str = "info") -> None:
        self.diagnostics.append((code, detail, level))


def _service(tmp_path):
    from dlfo_services.learner.main import Learner

    learner = Learner.__new__(Learner)  # the result's side only: no subscriptions, no worker
    learner.bus, learner.pub = _Bus(), SimpleNamespace(sent=[])
    learner.pub.put = learner.pub.sent.append
    learner.ckpt, learner.version, learner.architecture = tmp_path, 0, ""
    learner.rounds_trained, learner.start_blob, learner.published_blob = 0, None, None
    return learner


def test_the_service_reports_and_publishes_a_result_by_the_shared_names(tmp_path):
    import json

    learner = _service(tmp_path)
    res = RoundResult.from_wire(_result().to_wire())
    assert learner._take(res, full=True)
    info = learner.bus.info
    assert info[names.LAST_ROUND_SEEN_TRAJECTORIES] == 6 and info[names.LAST_ROUND_LEFT_OUT] == 1
    assert info[names.LAST_ROUND_UNIT] == "m" and info[names.LAST_ROUND_TRAJECTORIES] == 5
    assert info[names.LAST_ROUND_PAIRS] == 95
    assert info[names.status_field(names.HELDOUT_POS_ERR_M)] == 0.02
    assert names.WORKER_RSS_MB not in info  # the peak is unknown: neither size is reported
    # the fields the demo waits on, spelt as it reads them
    assert {"last_round_seen_trajectories", "last_round_seen_pairs", "last_round_left_out",
            "last_round_full"} <= set(info)
    assert names.status_field(names.FINAL_LOSS) not in info  # not finite: not published
    (w,) = learner.pub.sent
    assert w.metrics[names.HELDOUT_POS_ERR_NOMINAL_M] == 0.4 and w.version == 1
    assert learner.bus.diagnostics == [(names.DIAG_MIXED_DT, "two dt", "warn")]
    saved = json.loads((tmp_path / "latest.json").read_text())
    assert json.dumps(names.check_published(saved["metrics"])) == json.dumps(res.candidate.metrics.published())
    # a refused candidate: a diagnostic, nothing published
    assert not learner._take(_result(accept=False), full=False)
    assert learner.bus.diagnostics[-1][0] == names.DIAG_MODEL_NOT_PUBLISHED and len(learner.pub.sent) == 1


def test_a_checkpoint_with_a_renamed_metric_is_reported_and_the_learner_starts_fresh(tmp_path):
    import hashlib
    import json

    learner = _service(tmp_path)
    learner._call = lambda stop, fn, *args: "arch"  # the worker's verification of the weights
    blob = b"weights"
    metrics = {**_metrics().published(), "heldout_score": 0.1}
    (tmp_path / "latest.safetensors").write_bytes(blob)
    (tmp_path / "latest.json").write_text(json.dumps({"version": 4, "sha256": hashlib.sha256(blob).hexdigest(),
                                                      "metrics": metrics}))
    learner._resume()
    (code, detail, level), = learner.bus.diagnostics
    assert code == names.DIAG_CHECKPOINT_UNREADABLE and "heldout_score" in detail and level == "error"
    assert learner.version == 0 and learner.published_blob is None and not learner.pub.sent


@pytest.mark.timeout(300)
def test_a_worker_round_computes_scores_nominal_and_data_config_once(tmp_path, monkeypatch):
    """A whole round through the worker's entry point, text in and text out: the held-out
    scores, the nominal model and the data's config are each computed once, and what the
    service gets back parses as a round result whose metrics are published names."""
    from dlfo.config import factories, load_config
    from dlfo.learning import train
    from dlfo_services.learner import worker
    from tests.integration.test_learner_data import write_synthetic_snapshot

    cfg = load_config(None, ["learner.min_train_trajectories=1", "learner.held_out=2", "learner.threads=1"])
    write_synthetic_snapshot(cfg, tmp_path / "snap.bin")

    calls = {"score": 0, "data_config": 0, "build_model": 0}

    def counting(key, fn):
        def wrapped(*args, **kwargs):
            calls[key] += 1
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(train, "heldout_score", counting("score", train.heldout_score))
    monkeypatch.setattr(train, "data_config", counting("data_config", train.data_config))
    monkeypatch.setattr(factories, "build_model", counting("build_model", factories.build_model))
    monkeypatch.setattr(train, "build_model", factories.build_model)
    req = RoundRequest(config=cfg.model_dump(mode="json"), snapshot=str(tmp_path / "snap.bin"), min_trajectories=3,
                       iterations=2, held_out=2)
    text = worker.train_round(req.to_wire())
    assert isinstance(text, str)
    res = RoundResult.from_wire(text)
    assert res.candidate is not None, res.diagnostics
    assert res.seen == DataSeen(trajectories=3, pairs=60, left_out=0)
    assert res.memory is not None and res.memory.pid > 0
    h = res.candidate.metrics.heldout
    assert h.unit == names.UNIT_METRES and h.trajectories == 2 and h.published is None
    assert np.isfinite(h.nominal)
    assert calls == {"score": 2, "data_config": 1, "build_model": 1}  # candidate and nominal; once each
    assert set(res.candidate.metrics.published()) <= names.PUBLISHED


@pytest.mark.timeout(300)
def test_offline_training_names_its_held_out_scores_as_the_learner_publishes_them():
    """``dlfo train``'s metrics.json: ``heldout_pos_err_m`` is the learned model's error, a
    float (as in ``ModelWeights.metrics``), beside the nominal one; an observation loss
    when the held-out truth is incomplete."""
    import dataclasses
    import json

    from dlfo.config import load_config
    from dlfo.learning.train import data_config, fit_from_config, outcome_metrics
    from dlfo.model.synthetic import make_dataset

    cfg = load_config(None, ["learner.held_out=2", "learner.threads=1"])
    ts = make_dataset(n_traj=4, n_steps=20, n_points=cfg.learner.correspondences, seed=1)
    cfg = data_config(cfg, ts)
    out = json.loads(json.dumps(outcome_metrics(fit_from_config(cfg, ts, iterations=2)), default=float))
    assert isinstance(out[names.HELDOUT_POS_ERR_M], float) and isinstance(out[names.HELDOUT_POS_ERR_NOMINAL_M], float)
    assert out[names.HELDOUT_TRAJECTORIES] == 2
    assert out[names.HELDOUT_IMPROVEMENT] == pytest.approx(out[names.HELDOUT_POS_ERR_NOMINAL_M]
                                                           / out[names.HELDOUT_POS_ERR_M])
    states = ts.states.copy()
    states[-1, 3] = np.nan  # one held-out state unknown: no metre figure from any of them
    loss = outcome_metrics(fit_from_config(cfg, dataclasses.replace(ts, states=states), iterations=2))
    assert names.HELDOUT_POS_ERR_M not in loss and names.HELDOUT_IMPROVEMENT not in loss
    assert np.isfinite(loss[names.HELDOUT_OBS_LOSS]) and np.isfinite(loss[names.HELDOUT_OBS_LOSS_NOMINAL])
