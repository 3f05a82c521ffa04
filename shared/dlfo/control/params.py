"""Parameter models of the control core: the IDA-PBC law and the model hot-swap guard.

Pure pydantic (no numerical stack), so that the configuration tree (:mod:`dlfo.config`)
can hold them without loading the control law. The laws that use them:
:mod:`dlfo.control.ida_pbc` (:class:`IdaPbcParams`, :class:`GainParams`,
:class:`RawGains`), :mod:`dlfo.control.guard` (:class:`GuardParams`) and
:mod:`dlfo.control.change` (:class:`ChangeParams`).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Default translational natural frequency [rad/s] and damping ratio.
DEFAULT_OMEGA_P = 0.8
DEFAULT_ZETA_P = 1.0
#: Default rotational natural frequency [rad/s]: J_z omega_R^2 = 3 J at J_z = 0.4 kg m^2.
DEFAULT_OMEGA_R = math.sqrt(7.5)
DEFAULT_ZETA_R = 1.0
#: k_R1 / k_R2 of the parking potential. The paper uses 7 / 3, which at 20 Hz leaves up to
#: 3.3 deg of final yaw error from the five standard starts; 4 leaves at most 1.4 deg.
DEFAULT_BEARING_RATIO = 4.0
#: Line-of-sight lateral gain k_y [1/m] of the tracking potential.
DEFAULT_LATERAL_GAIN = 1.0
#: Tracking defaults: stiffer, since without integral action a force error F of the model
#: leaves a lag F / k_p (a 22 kg plant with 2.5x wheel damping under the nominal model:
#: RMSE 1.7 m at omega_p = 0.8, 0.2 m at 2.5 rad/s; the exact model tracks to < 1 cm).
TRACKING_OMEGA_P = 2.5
TRACKING_OMEGA_R = 4.0
TRACKING_LATERAL_GAIN = 2.0
#: Radius [m] of the radial fade of the parking potential's bearing terms.
DEFAULT_FADE_RADIUS_M = 0.3
#: Wheel torque limit [N m] (units of u).
DEFAULT_INPUT_LIMIT = 20.0
#: Integral action at pose goals (see IdaPbcController._integral): k_I [1/s], active radius
#: [m], clamp (fraction of the inputs' forward force) and stall speed [m/s]. For
#: m x'' + c x' + k x + k k_I int(x) = 0 the loop is stable for k_I < c / m = 2 zeta_p omega_p
#: (1.6 /s with the parking defaults).
DEFAULT_INTEGRAL_GAIN_PER_S = 0.3
DEFAULT_INTEGRAL_RADIUS_M = 0.15
DEFAULT_INTEGRAL_LIMIT_FRACTION = 0.02
DEFAULT_INTEGRAL_MAX_SPEED_MPS = 0.01
#: Heading integral k_psi [1/s^2] (times the model's yaw inertia: N m per rad s) and the
#: stall yaw rate [rad/s] below which it runs.
DEFAULT_INTEGRAL_YAW_GAIN_PER_S2 = 0.25
DEFAULT_INTEGRAL_MAX_RATE_RADPS = 0.01


class GainParams(BaseModel):
    """Closed-loop natural frequencies [rad/s] and damping ratios; gains follow from M."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    omega_p: float = Field(DEFAULT_OMEGA_P, ge=0.0)
    zeta_p: float = Field(DEFAULT_ZETA_P, ge=0.0)
    omega_R: float = Field(DEFAULT_OMEGA_R, ge=0.0)
    zeta_R: float = Field(DEFAULT_ZETA_R, ge=0.0)
    bearing_ratio: float = Field(DEFAULT_BEARING_RATIO, ge=0.0)
    lateral_gain_per_m: float = Field(DEFAULT_LATERAL_GAIN, ge=0.0)


class RawGains(BaseModel):
    """Absolute gains, used as given (not rescaled with the model)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    k_p: float = Field(ge=0.0)            # [N/m]
    k_R1: float = Field(ge=0.0)           # [J]
    k_R2: float = Field(ge=0.0)           # [J]
    k_psi: float = Field(ge=0.0)          # [J]
    K_dv: float = Field(ge=0.0)           # [N s/m]
    K_dw: float = Field(ge=0.0)           # [N m s/rad]
    lateral_gain_per_m: float = Field(DEFAULT_LATERAL_GAIN, ge=0.0)


#: The paper's simulation gains (k_p, k_R1, k_R2, K_d) = (1.2, 7, 3, diag(1.2 I, I)).
PAPER_SIM_GAINS = RawGains(k_p=1.2, k_R1=7.0, k_R2=3.0, k_psi=3.0, K_dv=1.2, K_dw=1.0)


#: What each variant of the law chooses (see :mod:`dlfo.control.ida_pbc`): the fade of
#: the bearing terms, the printed appendix gradient, the desired-momentum rate term and the
#: integral action at pose goals.
VARIANT_DEFAULTS: dict[str, dict[str, Any]] = {
    "corrected": {"fade": True, "printed_gradient": False, "momentum_rate": "full",
                  "integral_gain_per_s": DEFAULT_INTEGRAL_GAIN_PER_S,
                  "integral_yaw_gain_per_s2": DEFAULT_INTEGRAL_YAW_GAIN_PER_S2},
    "paper": {"fade": False, "printed_gradient": True, "momentum_rate": "printed",
              "integral_gain_per_s": 0.0, "integral_yaw_gain_per_s2": 0.0},
}


class IdaPbcParams(BaseModel):
    """Parameters of :class:`~dlfo.control.ida_pbc.IdaPbcController`.

    ``variant`` fills the fields of :data:`VARIANT_DEFAULTS` (``fade``,
    ``printed_gradient``, ``momentum_rate``, ``integral_gain_per_s``,
    ``integral_yaw_gain_per_s2``) that are not given or given as None; a value given
    explicitly overrides the variant's choice (an ablation). After validation these fields
    hold the resolved values, never None (so a dumped configuration reloads as the same
    law). A setting the resolved law would ignore is refused, naming the field:
    ``fade_radius_m`` other than its default with the fade off, an integral-action setting
    other than its default with that integral off, and ``parking_gains`` /
    ``tracking_gains`` other than their defaults together with ``raw_gains``.
    ``model_copy(update=...)`` does not validate: build a new instance to change the variant.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    variant: Literal["corrected", "paper"] = "corrected"
    potential: Literal["auto", "parking", "tracking"] = "auto"
    #: Gains used with the parking potential (pose goals).
    parking_gains: GainParams = Field(default_factory=GainParams)
    #: Gains used with the tracking potential (trajectories).
    tracking_gains: GainParams = Field(default_factory=lambda: GainParams(
        omega_p=TRACKING_OMEGA_P, omega_R=TRACKING_OMEGA_R,
        lateral_gain_per_m=TRACKING_LATERAL_GAIN))
    #: Absolute gains for both potentials instead (not rescaled with the model).
    raw_gains: RawGains | None = None
    #: Radius rho_0 [m] of the radial fade of the parking potential's bearing terms.
    fade_radius_m: float = Field(DEFAULT_FADE_RADIUS_M, gt=0.0)
    #: Apply the fade (not given / None: on for "corrected", off for "paper").
    fade: bool = True
    #: Use the printed appendix dR(p_e)/dp_e (not given / None: only for "paper").
    printed_gradient: bool = False
    #: Desired-momentum rate term (not given / None: "full" for "corrected", "printed" for
    #: "paper").
    momentum_rate: Literal["full", "naive", "printed"] = "full"
    #: Symmetric saturation of each input (wheel torque [N m] in torque mode).
    input_limit: float = Field(DEFAULT_INPUT_LIMIT, gt=0.0)
    #: Largest change of each input per second (None: no rate limit).
    rate_limit_per_s: float | None = Field(None, gt=0.0)
    #: Integral action at pose goals: rate k_I [1/s] at which the forward force the shaped
    #: potential demands is accumulated (0: off; not given / None: on for "corrected", off
    #: for "paper").
    integral_gain_per_s: float = Field(DEFAULT_INTEGRAL_GAIN_PER_S, ge=0.0)
    #: The integrator runs only within this distance [m] of the goal (reset outside it).
    integral_radius_m: float = Field(DEFAULT_INTEGRAL_RADIUS_M, gt=0.0)
    #: ... and only while the robot is (nearly) stalled, |v_x| below this [m/s]: the
    #: integrator then acts on what holds the robot (friction), not on the approach.
    integral_max_speed_mps: float = Field(DEFAULT_INTEGRAL_MAX_SPEED_MPS, gt=0.0)
    #: Anti-windup: the integral force stays below this fraction of the largest forward
    #: force the inputs can produce (``input_limit`` on every input).
    integral_limit_fraction: float = Field(DEFAULT_INTEGRAL_LIMIT_FRACTION, gt=0.0, le=1.0)
    #: Heading integral at pose goals: k_psi [1/s^2]; the yaw torque accumulates
    #: -k_psi M_wz psi_e dt (0: off; not given / None: on for "corrected", off for "paper").
    integral_yaw_gain_per_s2: float = Field(DEFAULT_INTEGRAL_YAW_GAIN_PER_S2, ge=0.0)
    #: ... only while |omega_z| is below this [rad/s] (and the forward gates hold).
    integral_max_rate_radps: float = Field(DEFAULT_INTEGRAL_MAX_RATE_RADPS, gt=0.0)

    @model_validator(mode="before")
    @classmethod
    def _fill_variant(cls, data: Any) -> Any:
        """Fill the variant's choices where not given (or given as None)."""
        if not isinstance(data, dict):
            return data
        defaults = VARIANT_DEFAULTS.get(data.get("variant", "corrected"))
        if defaults is None:            # not a variant: the field's own check reports it
            return data
        data = dict(data)
        for name, value in defaults.items():
            if data.get(name) is None:
                data[name] = value
        return data

    @model_validator(mode="after")
    def _refuse_ignored_settings(self) -> IdaPbcParams:
        """Refuse an explicit setting that the resolved law would ignore."""
        given = self.model_fields_set

        def changed(name: str) -> bool:
            field = type(self).model_fields[name]
            return name in given and getattr(self, name) != field.get_default(
                call_default_factory=True)

        ignored: list[tuple[str, str]] = []
        if not self.fade and changed("fade_radius_m"):
            ignored.append(("fade_radius_m", "the fade is off"))
        if self.integral_gain_per_s == 0.0 and self.integral_yaw_gain_per_s2 == 0.0:
            for name in ("integral_radius_m", "integral_max_speed_mps",
                         "integral_limit_fraction"):
                if changed(name):
                    ignored.append((name, "the integral action is off"))
        if self.integral_yaw_gain_per_s2 == 0.0 and changed("integral_max_rate_radps"):
            ignored.append(("integral_max_rate_radps", "the heading integral is off"))
        if self.raw_gains is not None:
            for name in ("parking_gains", "tracking_gains"):
                if changed(name):
                    ignored.append((name, "raw_gains replace it"))
        if ignored:
            name, why = ignored[0]
            raise ValueError(
                f"{name}={getattr(self, name)!r} has no effect with variant "
                f"{self.variant!r}: {why} (set what turns it on, or drop {name})")
        return self


class GuardParams(BaseModel):
    """When a pushed model may take over, and when a driving one is reverted."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: Off: every verified push takes over at the next tick (no live comparison).
    enabled: bool = True
    #: Seconds of driving kept as (state, command) pairs.
    window_s: float = Field(3.0, gt=0)
    #: Length of each open-loop rollout [s] (rounded to whole control periods, >= 1).
    horizon_s: float = Field(0.5, gt=0)
    #: A rollout starts at every ``stride``-th sample of the window.
    stride: int = Field(2, ge=1)
    #: ``planar``: no-slip diff drive on a flat floor (v_x, w_z); ``full``: the model's
    #: own 6-DOF equations (its lateral damping then has to stand in for the tyres).
    dynamics: Literal["planar", "full"] = "planar"
    #: RK4 steps per control period (None: 1 planar, 2 full).
    substeps: int | None = Field(None, ge=1)
    #: Metres of error per radian of heading error in the score.
    yaw_weight_m: float = Field(0.3, ge=0)
    #: A comparison needs this many rollouts ...
    min_rollouts: int = Field(8, ge=1)
    #: ... and this many samples in motion (|v_x| or |w_z| above the thresholds below).
    min_moving_samples: int = Field(10, ge=1)
    moving_speed_mps: float = Field(0.05, gt=0)
    moving_yaw_rate_rad_s: float = Field(0.1, gt=0)
    #: A candidate takes over if its error <= (1 + tolerance) current error + floor_m.
    tolerance: float = Field(0.2, ge=0)
    floor_m: float = Field(0.01, ge=0)
    #: A verified push arriving while the controller does not drive takes over at once.
    accept_when_inactive: bool = True
    #: Check the driving model's prediction error every this many ticks.
    check_every_ticks: int = Field(10, ge=1)
    #: Revert a driving model whose error exceeds this [m] (and its fallback's error).
    max_prediction_error_m: float = Field(0.05, gt=0)
    #: Revert a driving model once the position error has grown this much [m] above its
    #: smallest value since the model took over (or the reference or activation changed).
    max_tracking_error_m: float = Field(0.2, gt=0)


class ChangeParams(BaseModel):
    """When the controller reports that the robot's dynamics changed
    (:class:`dlfo.control.change.ChangeDetector`).

    Fed with the driving model's live prediction error [m] at each guard pass of the driving
    model (``check_every_ticks`` ticks apart: 0.5 s at the default 20 Hz, on a window of
    ``window_s`` = 3 s). A sample whose window holds a disturbance stays high for about the
    guard's ``window_s + horizon_s`` (3.5 s by default): ``hold_s`` is longer, so one bump
    or collision is not taken for a change.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: Off: the driving model is not watched for a change of the dynamics.
    enabled: bool = True
    #: The baseline: median of the errors of this first stretch after the (re)arm [s].
    baseline_s: float = Field(5.0, gt=0)
    #: The current level: median of the errors of this last stretch [s].
    window_s: float = Field(2.0, gt=0)
    #: A rise: the current level above ``rise_factor`` x the baseline (a 22 kg robot with
    #: 2.5x the wheel damping under the 16 kg nominal, tracking a 2 m circle: 23x; 26 kg:
    #: 1.55x) ...
    rise_factor: float = Field(1.5, gt=1)
    #: ... and above this error [m] (the exact model scores 0.4 mm on the simulated robot,
    #: 3 mm on the RK4 plant of :mod:`dlfo.control.plant`) ...
    min_error_m: float = Field(0.002, ge=0)
    #: ... without interruption for at least this long [s].
    hold_s: float = Field(5.0, gt=0)
    #: Samples further apart than this [s] (the robot stood still, the controller was
    #: inactive) restart the current level and a rise under way.
    max_gap_s: float = Field(2.0, gt=0)
