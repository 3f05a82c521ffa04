"""The configuration tree: files, overrides, and refusals that name the key."""

from __future__ import annotations

import subprocess

import pytest
import yaml

from dlfo.config import ConfigError, dump_config, load_config
from tests.conftest import dlfo_argv


def test_defaults_validate_and_dump_round_trip(tmp_path):
    cfg = load_config()
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(cfg))
    assert load_config(path) == cfg


def test_file_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"seed": 7, "learner": {"lr": 0.1}}))
    cfg = load_config(path, ["learner.lr=0.01", "bus.connect=[tcp/10.1.2.3:7447]"])
    assert cfg.seed == 7 and cfg.learner.lr == 0.01 and cfg.bus.connect == ["tcp/10.1.2.3:7447"]


@pytest.mark.parametrize(
    "override, fragment",
    [
        (["learner.lrr=1"], "unknown key 'learner.lrr'"),
        (["nosuch.key=1"], "unknown key 'nosuch'"),
        (["learner.lr=fast"], "'learner.lr'"),
        (["bus.status_period_s=-1"], "'bus.status_period_s'"),
        (["learner=3"], "'learner'"),
        (["no_equals_sign"], "section.key=value"),
        (["learner.model_options.massy=state"], "'learner.model_options.massy'"),
        (["learner.model_options.mass=heavy"], "'learner.model_options.mass'"),
        (["learner.window=1"], "'learner.window'"),
    ],
)
def test_bad_keys_and_types_are_named(override, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(None, override)
    assert fragment in str(info.value)


def test_the_learner_section_is_the_model_core_s_parameter_models():
    """The learner's fitting fields are declared once (FitSettings) and its model options
    are the model's own typed options: a config value reaches the fit unchanged."""
    from dlfo.config.factories import fit_params
    from dlfo.model.params import FitParams, FitSettings, ModelOptions

    cfg = load_config(None, ["learner.lr=0.01", "learner.penalty_scale_m=0.05", "learner.window=6",
                             "learner.model_options.mass=state", "learner.model_options.gain_rows=[5, 0]"])
    assert isinstance(cfg.learner, FitSettings)
    assert cfg.learner.model_options == ModelOptions(mass="state", gain_rows=(0, 5))
    fp = fit_params(cfg, iterations=7)
    assert isinstance(fp, FitParams)
    assert (fp.lr, fp.penalty_scale_m, fp.window, fp.iterations) == (0.01, 0.05, 6, 7)
    assert fit_params(cfg).iterations == cfg.learner.iterations == 150
    assert {n: getattr(fp, n) for n in FitSettings.model_fields if n != "iterations"} == {
        n: getattr(cfg.learner, n) for n in FitSettings.model_fields if n != "iterations"}


def test_learner_and_registration_correspondences_must_agree(tmp_path):
    same = load_config(None, ["learner.correspondences=25", "registration.correspondences=25"])
    assert same.learner.correspondences == same.registration.correspondences == 25
    for sets in (["learner.correspondences=25"], ["registration.correspondences=60"]):
        with pytest.raises(ConfigError) as exc:
            load_config(None, sets)
        text = str(exc.value)
        assert "learner.correspondences=" in text and "registration.correspondences=" in text, text
        assert "25" in text or "60" in text
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"learner": {"correspondences": 30}}))
    with pytest.raises(ConfigError, match=r"learner\.correspondences=30 differs from registration"
                                          r"\.correspondences=40"):
        load_config(path)


def test_bad_file_is_named(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("seed: [unclosed")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_config(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")


def test_cli_config_show_prints_effective_yaml():
    out = subprocess.run(dlfo_argv("config", "show", "--set", "seed=42"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert yaml.safe_load(out.stdout)["seed"] == 42


def test_cli_refuses_unknown_key_with_exit_code_2():
    out = subprocess.run(dlfo_argv("config", "show", "--set", "bus.nope=1"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "unknown key 'bus.nope'" in out.stderr


def test_cli_tools_say_when_no_router_answers():
    from tests.conftest import free_port

    out = subprocess.run(dlfo_argv("status", "--set", f"bus.connect=[tcp/127.0.0.1:{free_port()}]"),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 3 and "bus is not reachable" in out.stderr and "Traceback" not in out.stderr
