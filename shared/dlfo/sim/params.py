"""Parameter models of the simulated Clearpath Jackal and of the simulation itself.

Everything here is the robot's TRUE physics, as the simulator integrates it. The defaults
deliberately differ from the nominal model of the DLFO paper (Sec. 5.3: m = 16 kg,
inertia 0.4 I, dissipation 0.1 I) so that a controller built on the nominal model is
measurably off: the default robot weighs 22.0 kg and its wheel joints dissipate
0.25 N m s/rad. :func:`nominal_sim_params` gives a robot that matches the nominal model
(16.0 kg, composite inertia 0.4 I about the body origin, wheel damping 0.1 N m s/rad).

Frames and units: SI throughout. Body frame x forward, y left, z up, origin at the centre
of the wheel axle (the midpoint between the two wheel centres, one wheel radius above the
ground when the robot stands on a flat floor). The left wheel is at y = +track/2.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, PositiveFloat, model_validator

from dlfo.physics.params import (
    JACKAL_MASS_KG,
    JACKAL_TRACK_M,
    JACKAL_WHEEL_DAMPING_NMS,
    JACKAL_WHEEL_RADIUS_M,
    JACKAL_WHEEL_TIME_CONSTANT_S,
)

Vec3 = tuple[float, float, float]

#: Default total mass of the simulated robot [kg] (chassis 18.9 + wheels 2 x 1.3 + LiDAR 0.5).
DEFAULT_TRUE_MASS_KG = 22.0
#: Default true wheel joint damping [N m s/rad].
DEFAULT_TRUE_WHEEL_DAMPING = 0.25
#: Nominal wheel joint damping [N m s/rad] (the paper's dissipation 0.1 I).
NOMINAL_WHEEL_DAMPING = JACKAL_WHEEL_DAMPING_NMS
#: Nominal isotropic inertia about the body origin [kg m^2] (the paper's 0.4 I).
NOMINAL_INERTIA_KGM2 = 0.4
#: Tolerance when checking that the control period is a whole number of physics steps.
_PERIOD_RTOL = 1e-9


class _Params(BaseModel):
    """Immutable parameter model that rejects unknown fields."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class ChassisParams(_Params):
    """Chassis rigid body (collision box plus its mass properties).

    Attributes:
        mass_kg: chassis mass [kg] (without wheels, LiDAR, payload).
        size_m: full box lengths along body x, y, z [m]. The box must fit between the wheels.
        centre_m: box centre (and chassis centre of mass) in the body frame [m].
        inertia_kgm2: principal moments about the chassis centre of mass along the body axes
            [kg m^2]; None gives a solid box of ``mass_kg`` and ``size_m``.
    """

    mass_kg: PositiveFloat = 18.9
    size_m: Vec3 = (0.42, 0.24, 0.14)
    centre_m: Vec3 = (0.0, 0.0, 0.04)
    inertia_kgm2: Vec3 | None = None

    def principal_inertia(self) -> np.ndarray:
        """(3,) principal inertia about the chassis centre of mass [kg m^2]."""
        if self.inertia_kgm2 is not None:
            return np.asarray(self.inertia_kgm2, dtype=np.float64)
        return box_inertia(self.mass_kg, self.size_m)


class WheelParams(_Params):
    """The two driven wheels (solid cylinders on hinge joints about body y).

    Attributes:
        radius_m: wheel radius r [m].
        track_m: distance w between the wheel centre planes [m].
        width_m: tyre width [m].
        mass_kg: mass of one wheel [kg].
        damping: viscous joint damping [N m s/rad] (back-EMF and gearbox losses).
        frictionloss_nm: dry (Coulomb) joint friction [N m].
        armature_kgm2: reflected rotor inertia added to the joint [kg m^2].
        friction: MuJoCo tyre friction (sliding, torsional, rolling).
        solref: MuJoCo contact (time constant [s], damping ratio) of the tyre; a stiffer
            contact means less lateral creep of the axle centre.

    The tyre collides as a thin ellipsoid (one contact point under the wheel centre); a
    cylinder would touch the floor at both tyre edges and scrub when turning.
    """

    radius_m: PositiveFloat = JACKAL_WHEEL_RADIUS_M
    track_m: PositiveFloat = JACKAL_TRACK_M
    width_m: PositiveFloat = 0.04
    mass_kg: PositiveFloat = 1.3
    damping: NonNegativeFloat = DEFAULT_TRUE_WHEEL_DAMPING
    frictionloss_nm: NonNegativeFloat = 0.02
    armature_kgm2: NonNegativeFloat = 0.005
    friction: Vec3 = (1.0, 0.005, 0.0001)
    solref: tuple[float, float] = (0.01, 1.0)

    def axial_inertia(self) -> float:
        """Inertia of one wheel about its axle, rotor armature included [kg m^2]."""
        return 0.5 * self.mass_kg * self.radius_m**2 + self.armature_kgm2


class CasterParams(_Params):
    """Frictionless ball casters fixed to the chassis (massless, contact only).

    MuJoCo mixes contact parameters with max(); ``priority="1"`` on the caster geoms makes
    their own condim 1 / zero friction win, so they carry load but never resist motion.

    Attributes:
        radius_m: ball radius [m].
        x_m: body-frame x of each caster [m]; each sits on the ground plane at rest.
        ground_gap_m: gap between ball and floor at rest [m] (0: touching).
    """

    radius_m: PositiveFloat = 0.03
    x_m: tuple[float, ...] = (0.17, -0.17)
    ground_gap_m: NonNegativeFloat = 0.0


class PayloadParams(_Params):
    """Optional payload rigidly bolted to the chassis (a solid box, mass only, no collision).

    Attributes:
        mass_kg: payload mass [kg].
        offset_m: payload centre of mass in the body frame [m].
        size_m: box lengths used for its inertia [m].
    """

    mass_kg: PositiveFloat = 3.0
    offset_m: Vec3 = (0.10, 0.0, 0.12)
    size_m: Vec3 = (0.2, 0.2, 0.1)


#: Longest push :meth:`dlfo.sim.robot.SimRobot.push` accepts [s].
MAX_PUSH_DURATION_S = 5.0
#: Largest push force magnitude it accepts [N] (several times the robot's weight).
MAX_PUSH_FORCE_N = 1000.0


class PushParams(_Params):
    """A push on the chassis: a constant horizontal force for a while (a disturbance).

    Attributes:
        force_n: (F_x, F_y) in the world frame [N], finite, magnitude at most
            :data:`MAX_PUSH_FORCE_N`.
        duration_s: how long it acts [s, simulated time], in (0, :data:`MAX_PUSH_DURATION_S`].
    """

    force_n: tuple[float, float] = Field(default=(0.0, 0.0))
    duration_s: float = Field(gt=0.0, le=MAX_PUSH_DURATION_S, allow_inf_nan=False)

    @model_validator(mode="after")
    def _finite_and_bounded(self) -> PushParams:
        f = np.asarray(self.force_n, dtype=np.float64)
        if not np.all(np.isfinite(f)):
            raise ValueError(f"force_n must be finite, got {self.force_n}")
        if float(np.hypot(f[0], f[1])) > MAX_PUSH_FORCE_N:
            raise ValueError(f"force_n magnitude {np.hypot(f[0], f[1]):.6g} N exceeds {MAX_PUSH_FORCE_N:g} N")
        return self


class RobotParams(_Params):
    """True rigid-body parameters of the robot (LiDAR mass lives in :class:`LidarParams`)."""

    chassis: ChassisParams = Field(default_factory=ChassisParams)
    wheels: WheelParams = Field(default_factory=WheelParams)
    casters: CasterParams = Field(default_factory=CasterParams)
    payload: PayloadParams | None = None

    @model_validator(mode="after")
    def _chassis_fits_between_wheels(self) -> RobotParams:
        inner_gap = self.wheels.track_m - self.wheels.width_m
        if self.chassis.size_m[1] >= inner_gap:
            raise ValueError(
                f"chassis width {self.chassis.size_m[1]} m does not fit between the wheels "
                f"(inner gap {inner_gap} m)"
            )
        return self


class InputParams(_Params):
    """How the two-vector command u is interpreted and saturated.

    mode "torque": u = (tau_L, tau_R) [N m], applied to the wheel joints (DLFO Sec. 5.2).
    mode "velocity": u = (delta_omega_L, delta_omega_R) = omega* - omega [rad/s] (DLFO
    Sec. 5.3). At the start of each control period the set-point omega* = omega + u is
    latched and held; an internal wheel-speed loop running at the physics rate applies
    tau = J_loop (omega* - omega) / alpha + b omega, which makes each wheel a first-order
    system d omega/dt = (omega* - omega) / alpha while the robot drives straight.

    Attributes:
        mode: "torque" or "velocity".
        torque_limit_nm: motor torque saturation, both modes [N m].
        delta_omega_limit: saturation of |u| in velocity mode [rad/s].
        wheel_speed_limit: saturation of |omega*| in velocity mode [rad/s].
        time_constant_s: closed-loop wheel time constant alpha [s].
        loop_inertia_kgm2: per-wheel inertia J_loop the speed loop is tuned for [kg m^2];
            None: the straight-line effective inertia m r^2 / 2 + wheel axial inertia.
        compensate_damping: add the joint damping term b omega to the loop torque.
    """

    mode: Literal["torque", "velocity"] = "torque"
    torque_limit_nm: PositiveFloat = 10.0
    delta_omega_limit: PositiveFloat = 20.0
    wheel_speed_limit: PositiveFloat = 20.0
    time_constant_s: PositiveFloat = JACKAL_WHEEL_TIME_CONSTANT_S
    loop_inertia_kgm2: PositiveFloat | None = None
    compensate_damping: bool = True

    def command_limit(self) -> float:
        """Saturation of |u| for the active mode [N m or rad/s]."""
        return self.torque_limit_nm if self.mode == "torque" else self.delta_omega_limit


class PhysicsParams(_Params):
    """MuJoCo integration settings.

    Attributes:
        timestep_s: physics step [s].
        control_period_s: zero-order-hold period of one ``step`` call [s]; must be a whole
            number of physics steps.
        integrator: MuJoCo integrator name.
        cone: friction cone type; "elliptic" with a large ``impratio`` keeps tyre creep small.
        impratio: ratio of frictional to normal constraint impedance.
        gravity_m_s2: magnitude of gravity along -z [m/s^2].
    """

    timestep_s: PositiveFloat = 0.002
    control_period_s: PositiveFloat = 0.05
    integrator: Literal["Euler", "RK4", "implicit", "implicitfast"] = "implicitfast"
    cone: Literal["pyramidal", "elliptic"] = "elliptic"
    impratio: PositiveFloat = 10.0
    gravity_m_s2: PositiveFloat = 9.81

    @model_validator(mode="after")
    def _period_is_whole_steps(self) -> PhysicsParams:
        ratio = self.control_period_s / self.timestep_s
        if ratio < 1.0 or abs(ratio - round(ratio)) > _PERIOD_RTOL * ratio:
            raise ValueError(
                f"control_period_s={self.control_period_s} is not a whole number of "
                f"timestep_s={self.timestep_s}"
            )
        return self

    @property
    def n_substeps(self) -> int:
        """Physics steps per control period."""
        return int(round(self.control_period_s / self.timestep_s))


class LidarParams(_Params):
    """Spinning multi-beam LiDAR (Velodyne VLP-16 like).

    Attributes:
        n_beams: number of elevation channels.
        n_azimuth: azimuth steps per revolution.
        vfov_deg: (lowest, highest) beam elevation [deg]; beams are evenly spaced.
        min_range_m / max_range_m: returns outside [min, max] are dropped [m].
        rate_hz: revolutions per second (one scan per revolution).
        range_noise_std_m: standard deviation of Gaussian range noise [m].
        dropout_prob: probability that a valid return is dropped.
        translation_m: sensor origin in the body frame [m].
        rpy_rad: sensor orientation in the body frame, roll-pitch-yaw (R = Rz Ry Rx) [rad].
        mass_kg: sensor mass, lumped into the chassis [kg].
        housing_radius_m / housing_height_m: cylinder housing (collision, robot group).
        n_threads: threads that cast rays (1 or 2); mj_multiRay releases the GIL, so 2
            threads with their own MjData cut a 16x1024 scan from about 4.0 to 2.7 ms when a
            second core is idle, and gain nothing when the cores are busy.
        motion_skew: also record full revolutions whose azimuth columns are fired at their
            own times during the physics substeps (the distortion of a spinning sensor on a
            moving robot), one per ``1 / rate_hz``; retrieved with ``SimRobot.pop_sweeps``.
            On by default: the simulator's service publishes these sweeps, with per-point
            times, as a real spinning LiDAR's driver does.
    """

    n_beams: int = Field(default=16, ge=1)
    n_azimuth: int = Field(default=1024, ge=1)
    vfov_deg: tuple[float, float] = (-15.0, 15.0)
    min_range_m: NonNegativeFloat = 0.2
    max_range_m: PositiveFloat = 30.0
    rate_hz: PositiveFloat = 20.0
    range_noise_std_m: NonNegativeFloat = 0.01
    dropout_prob: float = Field(default=0.01, ge=0.0, le=1.0)
    translation_m: Vec3 = (0.0, 0.0, 0.30)
    rpy_rad: Vec3 = (0.0, 0.0, 0.0)
    mass_kg: NonNegativeFloat = 0.5
    housing_radius_m: PositiveFloat = 0.05
    housing_height_m: PositiveFloat = 0.07
    n_threads: int = Field(default=1, ge=1, le=2)
    motion_skew: bool = True

    @model_validator(mode="after")
    def _ranges_ordered(self) -> LidarParams:
        if not self.min_range_m < self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        if not self.vfov_deg[0] <= self.vfov_deg[1]:
            raise ValueError("vfov_deg must be (lowest, highest)")
        return self


class WorldParams(_Params):
    """Which world to load. ``seed`` varies obstacle placement in seeded worlds."""

    name: str = "room"
    seed: int = 0


class SimParams(_Params):
    """Everything that defines one simulated robot in one world."""

    robot: RobotParams = Field(default_factory=RobotParams)
    input: InputParams = Field(default_factory=InputParams)
    physics: PhysicsParams = Field(default_factory=PhysicsParams)
    lidar: LidarParams = Field(default_factory=LidarParams)
    world: WorldParams = Field(default_factory=WorldParams)


def box_inertia(mass_kg: float, size_m: Vec3) -> np.ndarray:
    """(3,) principal inertia of a solid box of full lengths ``size_m`` [kg m^2]."""
    a, b, c = (float(s) ** 2 for s in size_m)
    return mass_kg / 12.0 * np.array([b + c, a + c, a + b])


def _parallel_axis(mass: float, inertia_com: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """(3, 3) inertia about a point, given (3, 3) inertia about the COM at ``offset`` from it."""
    d = np.asarray(offset, dtype=np.float64)
    return inertia_com + mass * (float(d @ d) * np.eye(3) - np.outer(d, d))


def base_parts(
    robot: RobotParams, lidar: LidarParams
) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Parts lumped into the base body: (mass [kg], COM (3,), inertia about COM (3, 3)) each."""
    parts = [
        (
            robot.chassis.mass_kg,
            np.asarray(robot.chassis.centre_m, dtype=np.float64),
            np.diag(robot.chassis.principal_inertia()),
        )
    ]
    if lidar.mass_kg > 0.0:
        r, h = lidar.housing_radius_m, lidar.housing_height_m
        i_xy = lidar.mass_kg * (3.0 * r**2 + h**2) / 12.0
        parts.append(
            (
                lidar.mass_kg,
                np.asarray(lidar.translation_m, dtype=np.float64),
                np.diag([i_xy, i_xy, 0.5 * lidar.mass_kg * r**2]),
            )
        )
    if robot.payload is not None:
        pl = robot.payload
        parts.append(
            (
                pl.mass_kg,
                np.asarray(pl.offset_m, dtype=np.float64),
                np.diag(box_inertia(pl.mass_kg, pl.size_m)),
            )
        )
    return parts


def wheel_parts(robot: RobotParams) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """The two wheels as (mass, centre (3,), inertia about centre (3, 3)); armature excluded."""
    w = robot.wheels
    m, r, length = w.mass_kg, w.radius_m, w.width_m
    i_diam = m * (3.0 * r**2 + length**2) / 12.0
    inertia = np.diag([i_diam, 0.5 * m * r**2, i_diam])  # axle along body y
    return [(m, np.array([0.0, sign * w.track_m / 2.0, 0.0]), inertia) for sign in (1.0, -1.0)]


def combine_parts(
    parts: list[tuple[float, np.ndarray, np.ndarray]],
) -> tuple[float, np.ndarray, np.ndarray]:
    """Combine rigid parts: (total mass [kg], COM (3,), (3, 3) inertia about that COM)."""
    mass = sum(p[0] for p in parts)
    com = sum(p[0] * p[1] for p in parts) / mass
    inertia = sum(_parallel_axis(m_i, i_i, c_i - com) for m_i, c_i, i_i in parts)
    return float(mass), np.asarray(com), np.asarray(inertia)


def mass_properties(params: SimParams) -> tuple[float, np.ndarray, np.ndarray]:
    """Whole-robot rigid-body properties in the body frame.

    Returns:
        (total mass [kg], centre of mass (3,) [m], (3, 3) inertia about the BODY ORIGIN
        (axle centre) [kg m^2]), treating the wheels as rigidly attached: the blocks of the
        generalized mass M (DLFO Sec. 3) of a rigid body written at the body origin.
    """
    mass, com, inertia_com = combine_parts(
        base_parts(params.robot, params.lidar) + wheel_parts(params.robot)
    )
    return mass, com, _parallel_axis(mass, inertia_com, com)


def loop_inertia(params: SimParams) -> float:
    """Per-wheel inertia the velocity loop is tuned for [kg m^2] (straight-line effective)."""
    if params.input.loop_inertia_kgm2 is not None:
        return float(params.input.loop_inertia_kgm2)
    mass, _, _ = mass_properties(params)
    wheels = params.robot.wheels
    return 0.5 * mass * wheels.radius_m**2 + wheels.axial_inertia()


def nominal_sim_params(**overrides: object) -> SimParams:
    """A robot matching the DLFO paper's nominal Jackal model (Sec. 5.3).

    Total mass 16.0 kg, composite inertia 0.4 I about the body origin (chassis inertia is
    solved for), wheel damping 0.1 N m s/rad, no dry friction, no armature, no payload,
    LiDAR centred on the axle. ``overrides`` replace top-level fields of :class:`SimParams`
    (``input``, ``physics``, ``lidar``, ``world``); the robot itself is fixed. With an
    off-centre LiDAR override the inertia keeps small off-diagonal terms (mass 16 kg stays).

    Raises:
        TypeError: an unknown override name, or a ``lidar`` that is not :class:`LidarParams`.
    """
    lidar = overrides.get("lidar", LidarParams())
    if not isinstance(lidar, LidarParams):
        raise TypeError("lidar override must be a LidarParams")
    wheels = WheelParams(
        mass_kg=1.25, damping=NOMINAL_WHEEL_DAMPING, frictionloss_nm=0.0, armature_kgm2=0.0
    )
    chassis_mass = JACKAL_MASS_KG - 2.0 * wheels.mass_kg - lidar.mass_kg
    probe = RobotParams(chassis=ChassisParams(mass_kg=chassis_mass), wheels=wheels)
    others = base_parts(probe, lidar)[1:] + wheel_parts(probe)
    chassis_centre = np.asarray(probe.chassis.centre_m)
    target = NOMINAL_INERTIA_KGM2 * np.eye(3)
    rest = sum(_parallel_axis(m_i, i_i, c_i) for m_i, c_i, i_i in others)
    chassis_com_inertia = (
        target - rest - _parallel_axis(chassis_mass, np.zeros((3, 3)), chassis_centre)
    )
    diag = tuple(float(v) for v in np.diag(chassis_com_inertia))
    chassis = ChassisParams(mass_kg=chassis_mass, inertia_kgm2=diag)  # type: ignore[arg-type]
    unknown = set(overrides) - {"input", "physics", "lidar", "world"}
    if unknown:
        raise TypeError(f"unknown overrides {sorted(unknown)}")
    fields = {k: v for k, v in overrides.items() if k != "lidar"}
    return SimParams(robot=RobotParams(chassis=chassis, wheels=wheels), lidar=lidar, **fields)  # type: ignore[arg-type]
