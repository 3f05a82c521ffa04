"""Parameter models of the control core: the IDA-PBC variant's resolution and its refusals,
and that they load without the numerical stack."""

import subprocess
import sys

import pytest
from pydantic import ValidationError

from dlfo.config import ConfigError, validate_tree
from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.models import nominal_control_model
from dlfo.control.params import PAPER_SIM_GAINS, GainParams, IdaPbcParams

#: What each variant resolved to before the variant was validated (the controller's own
#: resolution of the None fields).
RESOLVED = {
    "corrected": dict(fade=True, printed_gradient=False, momentum_rate="full",
                      integral_gain_per_s=0.3, integral_yaw_gain_per_s2=0.25),
    "paper": dict(fade=False, printed_gradient=True, momentum_rate="printed",
                  integral_gain_per_s=0.0, integral_yaw_gain_per_s2=0.0),
}


def _resolved(p: IdaPbcParams) -> dict:
    return {name: getattr(p, name) for name in RESOLVED["corrected"]}


def _law(p: IdaPbcParams) -> dict:
    c = IdaPbcController(nominal_control_model(), p)
    return dict(fade=c._fade, printed_gradient=c._printed, momentum_rate=c._rate,
                integral_gain_per_s=c._k_int, integral_yaw_gain_per_s2=c._k_yaw)


@pytest.mark.parametrize("variant", ["corrected", "paper"])
def test_each_variant_resolves_to_its_choices(variant):
    spellings = [IdaPbcParams(variant=variant),
                 IdaPbcParams(variant=variant, **{k: None for k in RESOLVED[variant]}),
                 IdaPbcParams.model_validate({"variant": variant, "fade": None})]
    if variant == "corrected":
        spellings.append(IdaPbcParams())
    for p in spellings:
        assert _resolved(p) == RESOLVED[variant]
        assert _law(p) == RESOLVED[variant]
        assert all(type(getattr(p, k)) is type(v) for k, v in RESOLVED[variant].items())
        # a dumped configuration reloads as the same law
        assert IdaPbcParams.model_validate(p.model_dump(mode="json")) == p


def test_explicit_choices_override_the_variant():
    assert IdaPbcParams(printed_gradient=True).printed_gradient is True
    assert IdaPbcParams(fade=False).fade is False
    assert IdaPbcParams(momentum_rate="naive").momentum_rate == "naive"
    paper = IdaPbcParams(variant="paper", fade=True, integral_gain_per_s=0.5)
    assert (paper.fade, paper.integral_gain_per_s, paper.printed_gradient) == (True, 0.5, True)
    assert _law(paper)["fade"] is True and _law(paper)["integral_gain_per_s"] == 0.5
    assert IdaPbcParams.model_validate(paper.model_dump()) == paper
    # settings that do take effect are accepted with any variant
    IdaPbcParams(variant="paper", raw_gains=PAPER_SIM_GAINS)
    IdaPbcParams(integral_gain_per_s=5.0, integral_limit_fraction=0.001)
    IdaPbcParams(variant="paper", fade=True, fade_radius_m=0.5)


@pytest.mark.parametrize("kwargs, field", [
    (dict(variant="paper", fade_radius_m=0.5), "fade_radius_m"),
    (dict(fade=False, fade_radius_m=0.5), "fade_radius_m"),
    (dict(variant="paper", integral_radius_m=0.3), "integral_radius_m"),
    (dict(integral_gain_per_s=0.0, integral_yaw_gain_per_s2=0.0, integral_max_speed_mps=0.1),
     "integral_max_speed_mps"),
    (dict(variant="paper", integral_gain_per_s=0.3, integral_max_rate_radps=0.1),
     "integral_max_rate_radps"),
    (dict(raw_gains=PAPER_SIM_GAINS, parking_gains=GainParams(omega_p=1.0)), "parking_gains"),
])
def test_contradictory_settings_are_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValidationError, match=field):
        IdaPbcParams(**kwargs)


def test_variant_through_the_configuration_tree():
    cfg = validate_tree({"controller": {"law": {"variant": "paper"}}})
    assert _resolved(cfg.controller.law) == RESOLVED["paper"]
    with pytest.raises(ConfigError, match="fade_radius_m"):
        validate_tree({"controller": {"law": {"variant": "paper", "fade_radius_m": 0.5}}})
    with pytest.raises(ConfigError, match="controller.law.variant"):
        validate_tree({"controller": {"law": {"variant": "printed"}}})


def test_parameters_and_configuration_load_without_the_numerical_stack():
    code = ("import sys, dlfo.control.params, dlfo.config.sections; "
            "heavy = [m for m in ('torch', 'torchdiffeq', 'scipy', 'mujoco', 'open3d') "
            "if m in sys.modules]; print(heavy); sys.exit(1 if heavy else 0)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"PYTHONPATH": ":".join(sys.path)})
    assert run.returncode == 0, run.stdout + run.stderr
