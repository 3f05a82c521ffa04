"""``--paper`` of ``dlfo collect``, ``dlfo train`` and ``dlfo demo`` reads the one ``paper``
preset; the values each command takes from it are the preset's specification."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest

import dlfo.apps.collect as collect_app
import dlfo.learning.train as train_app
from dlfo.apps.demo import demo_config
from dlfo.config import ConfigError, DlfoConfig, load_config
from dlfo.config.presets import PRESETS, preset_overlay, with_preset

#: A config whose values differ from every value of the preset.
OTHER = ["collect.trajectories=3", "collect.steps=20", "collect.dt_s=0.1", "learner.iterations=7",
         "learner.online_iterations=5", "learner.correspondences=20", "registration.correspondences=20"]

#: What ``--paper`` sets, per command (the paper's (N, D, M, dt) = (250, 32, 40, 0.05), 400
#: iterations): collect the data shape, train the iterations, demo all of it.
PAPER_COLLECT = {"collect.trajectories": 32, "collect.steps": 250, "collect.dt_s": 0.05}
PAPER_TRAIN = {"learner.iterations": 400}
PAPER_DEMO = {**PAPER_COLLECT, **PAPER_TRAIN, "learner.online_iterations": 400, "learner.correspondences": 40,
              "registration.correspondences": 40}


def _flat(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _changed(before: DlfoConfig, after: DlfoConfig) -> dict[str, Any]:
    a, b = _flat(before.model_dump(mode="json")), _flat(after.model_dump(mode="json"))
    return {k: v for k, v in b.items() if a.get(k) != v}


def _collect_cfg(cfg: DlfoConfig, monkeypatch: pytest.MonkeyPatch) -> DlfoConfig:
    seen = {}

    def fake_collect(c: DlfoConfig, output: Any, stop: Any = None) -> dict:
        seen["cfg"] = c
        return {"steps": 0, "trajectories": 0, "messages": 0}

    monkeypatch.setattr(collect_app, "collect", fake_collect)
    assert collect_app.cli_collect(cfg, argparse.Namespace(paper=True, output="unused.mcap")) == 0
    return seen["cfg"]


def _train_cfg(cfg: DlfoConfig, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> DlfoConfig:
    seen = {}

    def fake_build(rec: Any, dt: float, m_corr: int, cfg: DlfoConfig) -> None:
        seen["cfg"] = cfg
        raise ValueError("stop here")

    monkeypatch.setattr(train_app.Recording, "from_mcap", staticmethod(lambda *a, **k: None))
    monkeypatch.setattr(train_app, "recording_dt", lambda rec: None)
    monkeypatch.setattr(train_app, "build_trajectories", fake_build)
    bag = tmp_path / "a.mcap"
    bag.write_bytes(b"")
    with pytest.raises(SystemExit, match="stop here"):
        train_app.cli_train(cfg, argparse.Namespace(paper=True, output=str(tmp_path / "out"), mcap=[str(bag)]))
    return seen["cfg"]


@pytest.mark.parametrize("overrides", [[], OTHER], ids=["defaults", "other-values"])
def test_paper_sets_the_same_values_as_before(overrides: list[str], monkeypatch: pytest.MonkeyPatch,
                                              tmp_path: Path) -> None:
    cfg = load_config(None, overrides)
    expect = lambda spec: {k: v for k, v in spec.items() if _flat(cfg.model_dump(mode="json"))[k] != v}  # noqa: E731
    assert _changed(cfg, _collect_cfg(cfg, monkeypatch)) == expect(PAPER_COLLECT)
    assert _changed(cfg, _train_cfg(cfg, monkeypatch, tmp_path)) == expect(PAPER_TRAIN)
    endpoint = "tcp/127.0.0.1:7447"
    base = demo_config(cfg, argparse.Namespace(paper=False), endpoint, tmp_path)
    paper = demo_config(cfg, argparse.Namespace(paper=True), endpoint, tmp_path)
    assert _changed(base, paper) == expect(PAPER_DEMO)


def test_the_paper_preset_is_one_overlay() -> None:
    assert _flat(PRESETS["paper"]) == PAPER_DEMO
    assert preset_overlay("paper", only=["learner.iterations"]) == {"learner": {"iterations": 400}}
    assert preset_overlay("paper", only=["collect"]) == {"collect": PRESETS["paper"]["collect"]}


def test_unknown_presets_and_keys_are_named() -> None:
    with pytest.raises(ConfigError, match="unknown preset 'fast'"):
        with_preset(DlfoConfig(), "fast")
    with pytest.raises(ConfigError, match="no 'learner.lr'"):
        with_preset(DlfoConfig(), "paper", only=["learner.lr"])
