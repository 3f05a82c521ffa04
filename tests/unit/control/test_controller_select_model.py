"""``select_model`` on ``controller/command``: named models, or a model file inside the
configured model directory; anything else is refused with a diagnostic, and the model
in use stays."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from dlfo.config import load_config  # noqa: E402
from dlfo.wire import messages as m  # noqa: E402
from dlfo.wire import topics  # noqa: E402
from dlfo_services.controller.main import ControllerService, ModelRejected, selectable_model  # noqa: E402


class _Bus:
    def __init__(self):
        self.subs, self.info, self.diags, self.counters = {}, {}, [], {}

    def publisher(self, topic, **_kw):
        return self

    def put(self, msg):
        return msg

    def subscribe(self, topic, cb, **_kw):
        self.subs[topic.name] = cb

    def diagnostic(self, code, detail, *, key="", level="warn"):
        self.diags.append((code, key, detail))

    def count(self, name, n=1):
        self.counters[name] = self.counters.get(name, 0) + n


@pytest.fixture
def model_dir(tmp_path) -> Path:
    from dlfo.model import PortHamiltonianSE3, make_nominal, save_weights

    models = tmp_path / "models"
    (models / "run1").mkdir(parents=True)
    (models / "run1" / "model.safetensors").write_bytes(save_weights(PortHamiltonianSE3(make_nominal())))
    (models / "notes.txt").write_text("not a model")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "model.safetensors").write_bytes((models / "run1" / "model.safetensors").read_bytes())
    os.symlink(outside / "model.safetensors", models / "escape.safetensors")
    return models


def _controller(model_dir: Path, *sets: str) -> tuple[ControllerService, _Bus]:
    bus = _Bus()
    cfg = load_config(None, ["controller.trigger=state", "controller.model=nominal", "controller.autostart=false",
                             f"controller.model_dir={model_dir}", *sets])
    return ControllerService(bus, cfg), bus


def _select(ctl: ControllerService, bus: _Bus, name: str) -> None:
    bus.subs[topics.CONTROLLER_COMMAND.name](m.ControllerCommand(action="select_model", model=name))
    ctl.tick()  # a selection takes effect between two ticks


def test_named_models_and_a_file_in_the_model_dir_are_taken(model_dir):
    ctl, bus = _controller(model_dir)
    _select(ctl, bus, str(model_dir / "run1" / "model.safetensors"))
    assert ctl.version == "model" and not ctl.follow_pushes
    _select(ctl, bus, "oracle")
    assert ctl.version == "oracle"
    _select(ctl, bus, "latest")
    assert ctl.follow_pushes and ctl.version == "nominal"  # nothing pushed yet
    # a path relative to the working directory that lies in the folder
    cwd = Path.cwd()
    os.chdir(model_dir.parent)
    try:
        _select(ctl, bus, "models/run1/../run1/model.safetensors")
    finally:
        os.chdir(cwd)
    assert ctl.version == "model"
    assert bus.diags == []


@pytest.mark.parametrize("name, reason", [
    ("/etc/passwd", "outside the model directory"),
    ("{outside}", "outside the model directory"),
    ("{models}/../elsewhere/model.safetensors", "outside the model directory"),
    ("{models}/escape.safetensors", "outside the model directory"),  # a link out of the folder
    ("{models}/notes.txt", "not a .safetensors file"),
    ("{models}/run1", "not a .safetensors file"),
    ("{models}/missing.safetensors", "no such file"),
    ("", "not a model name or file"),
    ("nominal\n", "not a model name or file"),
    ("Nominal", "no such file"),
])
def test_anything_else_is_refused_with_a_diagnostic_and_the_model_kept(model_dir, name, reason):
    ctl, bus = _controller(model_dir)
    _select(ctl, bus, "oracle")
    name = name.format(models=model_dir, outside=model_dir.parent / "elsewhere" / "model.safetensors")
    _select(ctl, bus, name)
    assert ctl.version == "oracle"
    assert len(bus.diags) == 1
    code, key, detail = bus.diags[0]
    assert code == "model_refused" and key == topics.CONTROLLER_COMMAND.name
    assert reason in detail and f"under {model_dir}" in detail
    assert bus.info["model_refused"].startswith("select ")


def test_oracle_is_refused_where_it_is_turned_off(model_dir):
    ctl, bus = _controller(model_dir, "controller.allow_oracle=false")
    _select(ctl, bus, "oracle")
    assert ctl.version == "nominal"
    assert [d[0] for d in bus.diags] == ["model_refused"] and "simulation" in bus.diags[0][2]
    with pytest.raises(ModelRejected, match="or a .safetensors file under"):
        selectable_model("x", model_dir, allow_oracle=False)


def test_a_file_that_is_no_model_is_refused_after_the_path_check(model_dir):
    bad = model_dir / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    ctl, bus = _controller(model_dir)
    _select(ctl, bus, str(bad))
    assert ctl.version == "nominal"
    assert [d[0] for d in bus.diags] == ["model_refused"]
