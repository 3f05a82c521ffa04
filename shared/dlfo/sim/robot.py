"""The simulated Clearpath Jackal: MuJoCo physics, wheel command modes and the LiDAR.

Frames: world z up. Body frame x forward, y left, z up, origin at the axle centre (midpoint
of the two wheel centres, one wheel radius above a flat floor). The pose (p, R) maps body to
world; the twist (v, omega) is the velocity of the body origin and the angular velocity,
both in the body frame (``mj_objectVelocity`` with ``mjOBJ_XBODY``, local). This is the
state convention of DLFO Sec. 3 (and :mod:`dlfo.physics.terms`).

Commands (see :class:`~dlfo.sim.params.InputParams`): u (2,) = (left, right), torques
[N m] in "torque" mode, wheel-speed increments omega* - omega [rad/s] in "velocity" mode,
held constant over one control period (zero-order hold) and saturated.

Experiments change the robot while it drives: :meth:`SimRobot.set_payload` adds, changes
or removes a payload without stopping (the state carries over), and :meth:`SimRobot.push`
applies a short external force to the chassis (a disturbance; the robot is unchanged).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import ValidationError

from dlfo.sim.errors import InvalidCommandError, InvalidPoseError, SimDivergedError, SimError
from dlfo.sim.excitation import sample_start_pose
from dlfo.sim.lidar import LidarScan, SpinningLidar, SweepRecorder
from dlfo.sim.mjcf import BASE_BODY, WHEEL_ACTUATORS, WHEEL_JOINTS, build_mjcf
from dlfo.sim.params import PayloadParams, PushParams, SimParams, WorldParams, loop_inertia
from dlfo.sim.world import WorldSpec, make_world

#: Physics time the robot is left to settle on its wheels and casters after a reset [s].
SETTLE_TIME_S = 0.2
#: Radius of the disc that must be free of obstacles at a reset pose [m].
ROBOT_CLEARANCE_M = 0.35
#: MuJoCo warnings after which it has silently reset the data (the step is then invalid).
_DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


def _divergence_count(data: mujoco.MjData) -> int:
    """Number of divergence warnings MuJoCo has raised on ``data`` so far."""
    return sum(int(data.warning[w].number) for w in _DIVERGENCE_WARNINGS)


def _validation_text(exc: ValidationError) -> str:
    """A pydantic error as one line: ``field: problem; ...``."""
    return "; ".join(
        f"{'.'.join(str(x) for x in e['loc']) or 'value'}: {e['msg']}" for e in exc.errors()
    )


def _joint_layout(m: mujoco.MjModel) -> tuple:
    """What must match for one model's qpos / qvel to mean the same in another."""
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt))
    return (
        m.nq, m.nv, m.nu, m.na, names,
        tuple(m.jnt_type), tuple(m.jnt_qposadr), tuple(m.jnt_dofadr), tuple(m.jnt_bodyid),
    )


@dataclass(frozen=True)
class SimState:
    """Ground-truth robot state at one instant (float64 arrays, copies).

    Attributes:
        t: simulation time [s].
        p: (3,) body origin in the world frame [m].
        quat_wxyz: (4,) unit quaternion, body -> world.
        R: (3, 3) rotation matrix, body -> world.
        v: (3,) linear velocity of the body origin, body frame [m/s].
        omega: (3,) angular velocity, body frame [rad/s].
        wheel_speeds: (2,) (left, right) wheel joint speeds [rad/s] (positive drives forward).
        wheel_angles: (2,) (left, right) wheel joint angles [rad].
        wheel_torques: (2,) motor torques applied during the last physics step [N m].
        u_applied: (2,) the last command after saturation (torque [N m] or delta omega [rad/s]).
    """

    t: float
    p: np.ndarray
    quat_wxyz: np.ndarray
    R: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    wheel_speeds: np.ndarray
    wheel_angles: np.ndarray
    wheel_torques: np.ndarray
    u_applied: np.ndarray

    @property
    def yaw(self) -> float:
        """Heading about world z [rad]."""
        return float(np.arctan2(self.R[1, 0], self.R[0, 0]))

    @property
    def twist(self) -> np.ndarray:
        """(6,) body twist (v, omega)."""
        return np.concatenate([self.v, self.omega])

    @property
    def T_world_body(self) -> np.ndarray:
        """(4, 4) homogeneous pose body -> world."""
        t = np.eye(4)
        t[:3, :3] = self.R
        t[:3, 3] = self.p
        return t


class SimRobot:
    """One simulated Jackal in one world.

    Args:
        params: true robot and simulation parameters (defaults: :class:`SimParams()`).
        world: world name overriding ``params.world.name``.
        seed: seed of the sensor-noise generator; same seed + same commands -> same
            states and scans.
    """

    def __init__(
        self, params: SimParams | None = None, *, world: str | None = None, seed: int = 0
    ) -> None:
        self.params = params if params is not None else SimParams()
        self._rng = np.random.default_rng(seed)
        self._u_applied = np.zeros(2)
        self._gain = loop_inertia(self.params) / self.params.input.time_constant_s  # [N m s/rad]
        self._lidar_on = True
        self._push_force = np.zeros(3)  # world frame [N]
        self._push_steps = 0  # physics steps the push still lasts
        #: Wall time spent casting LiDAR rays since construction [s] (``step`` and ``scan``).
        self.lidar_s = 0.0
        self._load(make_world(world or self.params.world.name, self.params.world.seed))

    def _record_world(self, world: WorldSpec) -> None:
        """Keep ``params.world`` equal to the loaded world (for logging the effective config)."""
        self.params = self.params.model_copy(
            update={"world": WorldParams(name=world.name, seed=world.seed)}
        )

    # ------------------------------------------------------------------ setup
    def _load(self, world: WorldSpec) -> None:
        """Compile ``world`` with the robot and reset to the world's default start."""
        old = getattr(self, "_lidar", None)
        if old is not None:
            old.close()
        self.world = world
        self._record_world(world)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.params, world))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, BASE_BODY)
        joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in WHEEL_JOINTS]
        self._wheel_dof = np.array([m.jnt_dofadr[j] for j in joints])
        self._wheel_qpos = np.array([m.jnt_qposadr[j] for j in joints])
        self._act = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in WHEEL_ACTUATORS]
        )
        self._lidar: SpinningLidar = SpinningLidar(m, self.params.lidar, self._body, self._rng)
        self._sweep = SweepRecorder(self._lidar, 0.0) if self.params.lidar.motion_skew else None
        self._sweeps: list[LidarScan] = []
        self.reset(*world.default_start)

    def set_world(self, name: str, *, seed: int | None = None) -> SimState:
        """Load world ``name`` (layout ``seed``, default ``params.world.seed``) and reset there."""
        self._load(make_world(name, self.params.world.seed if seed is None else seed))
        return self.state()

    def set_lidar(self, enabled: bool) -> None:
        """Cast the LiDAR during ``step`` or not (a run that needs no clouds saves the
        casting, several milliseconds per revolution). Off: ``pop_sweeps`` stays empty and a
        sweep in progress is dropped; back on: the next sweep starts at the current time.
        :meth:`scan` casts either way."""
        if enabled and not self._lidar_on and self._sweep is not None:
            self._sweep.restart(self.time)
        self._lidar_on = bool(enabled)
        self._sweeps = []

    def set_payload(
        self,
        mass_kg: float,
        offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        size_m: tuple[float, float, float] | None = None,
    ) -> SimState:
        """Bolt a payload of ``mass_kg`` [kg] with its centre of mass at ``offset_m`` [m, body
        frame] onto the chassis (box of ``size_m`` [m] for its inertia, default
        :class:`~dlfo.sim.params.PayloadParams`'s), replacing any payload; mass 0 removes it.

        The change happens at this instant without stopping: the model is rebuilt with the
        new mass properties and every joint position and velocity (the pose, the body twist,
        the wheel angles and speeds), the held wheel command, a push in progress, the clock,
        the world, the LiDAR setting, a LiDAR sweep in progress and the noise generator carry
        over. The payload is lumped into the chassis' inertia, so the joint layout is
        unchanged. The next :meth:`step` runs the new dynamics from the old state.

        Returns:
            The state right after the change: the same pose and twist as before it.

        Raises:
            InvalidCommandError: the mass is negative or not finite, or the offset or size
                is not valid for :class:`~dlfo.sim.params.PayloadParams`.
            SimError: the rebuilt model's joint layout differs from the current one (the
                state cannot be carried over); the robot is left as it was.
        """
        if not np.isfinite(mass_kg) or mass_kg < 0.0:
            raise InvalidCommandError(f"payload mass must be finite and >= 0 kg, got {mass_kg}")
        try:
            kw: dict = {"mass_kg": float(mass_kg), "offset_m": tuple(offset_m)}
            if size_m is not None:
                kw["size_m"] = tuple(size_m)
            payload = PayloadParams(**kw) if mass_kg > 0.0 else None
            if payload is not None and not np.all(np.isfinite(payload.offset_m + payload.size_m)):
                raise InvalidCommandError(
                    f"payload offset and size must be finite, got {payload.offset_m}, {payload.size_m}"
                )
            params = self.params.model_copy(
                update={"robot": self.params.robot.model_copy(update={"payload": payload})}
            )
            params = SimParams.model_validate(params.model_dump())  # re-check the whole robot
        except ValidationError as exc:
            raise InvalidCommandError(f"payload: {_validation_text(exc)}") from exc
        old_m, old_d = self.model, self.data
        model = mujoco.MjModel.from_xml_string(build_mjcf(params, self.world))
        if _joint_layout(model) != _joint_layout(old_m):
            raise SimError(
                "the robot with the new payload has a different joint layout "
                f"(nq {old_m.nq} -> {model.nq}, nv {old_m.nv} -> {model.nv}): its state "
                "cannot be carried over"
            )
        data = mujoco.MjData(model)
        data.time = old_d.time
        data.qpos[:] = old_d.qpos
        data.qvel[:] = old_d.qvel
        data.act[:] = old_d.act
        data.ctrl[:] = old_d.ctrl
        data.qacc_warmstart[:] = old_d.qacc_warmstart
        data.xfrc_applied[:] = old_d.xfrc_applied
        mujoco.mj_forward(model, data)
        self.model, self.data, self.params = model, data, params
        self._gain = loop_inertia(params) / params.input.time_constant_s
        lidar = SpinningLidar(model, params.lidar, self._body, self._rng)
        self._lidar.close()
        self._lidar = lidar
        if self._sweep is not None:
            self._sweep.lidar = lidar  # same beams and world: the sweep in progress goes on
        return self.state()

    @property
    def total_mass_kg(self) -> float:
        """Mass of the whole robot as MuJoCo integrates it (chassis, LiDAR, payload, wheels) [kg]."""
        return float(self.model.body_subtreemass[self._body])

    def push(self, force_n: tuple[float, float] | np.ndarray, duration_s: float) -> None:
        """Push the chassis with a constant horizontal force for ``duration_s`` simulated
        seconds, starting with the next :meth:`step`; then the force is removed.

        ``force_n`` = (F_x, F_y) [N] in the world frame, applied at the chassis' centre of
        mass (``data.xfrc_applied``, so it adds no torque about that point). The duration is
        rounded to whole physics steps (at least one); the push may end inside a control
        period. A disturbance, not a dynamics change: the robot's parameters stay as they
        are. A new push replaces one in progress; :meth:`reset` and :meth:`set_world`
        cancel it; it does not advance while nothing is stepped.

        Raises:
            InvalidCommandError: the force is not two finite values within
                ``PushParams``' bound, or the duration is not in (0,
                :data:`~dlfo.sim.params.MAX_PUSH_DURATION_S`] s.
        """
        arr = np.asarray(force_n, dtype=np.float64).reshape(-1)
        if arr.shape != (2,):
            raise InvalidCommandError(f"push force must be (F_x, F_y) [N], got shape {arr.shape}")
        try:
            push = PushParams(force_n=(float(arr[0]), float(arr[1])), duration_s=float(duration_s))
        except ValidationError as exc:
            raise InvalidCommandError(f"push: {_validation_text(exc)}") from exc
        dt = self.model.opt.timestep
        self._push_force = np.array([push.force_n[0], push.force_n[1], 0.0])
        self._push_steps = max(1, int(round(push.duration_s / dt)))

    @property
    def push_remaining_s(self) -> float:
        """Simulated time the current push still lasts [s] (0 when none)."""
        return self._push_steps * float(self.model.opt.timestep)

    @property
    def external_force_n(self) -> np.ndarray:
        """(3,) external force on the chassis now, world frame [N] (zero between pushes)."""
        return self.data.xfrc_applied[self._body, :3].copy()

    def _cancel_push(self) -> None:
        self._push_steps = 0
        self._push_force = np.zeros(3)
        self.data.xfrc_applied[self._body, :] = 0.0

    @property
    def lidar_enabled(self) -> bool:
        """Whether ``step`` casts the LiDAR (:meth:`set_lidar`)."""
        return self._lidar_on

    def close(self) -> None:
        """Release the LiDAR helper thread."""
        self._lidar.close()

    # ------------------------------------------------------------------ properties
    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def T_body_sensor(self) -> np.ndarray:
        """(4, 4) LiDAR extrinsic, sensor -> body."""
        return self._lidar.T_body_sensor.copy()

    @property
    def lidar(self) -> SpinningLidar:
        """The LiDAR model (beam directions, extrinsic)."""
        return self._lidar

    # ------------------------------------------------------------------ control
    def reset(
        self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, *, seed: int | None = None
    ) -> SimState:
        """Place the robot at rest at (x, y) [m] with heading ``yaw`` [rad] and zero the clock.

        The robot settles on its wheels for :data:`SETTLE_TIME_S` before the clock is zeroed;
        a push in progress (:meth:`push`) is cancelled. ``seed`` re-seeds the sensor-noise
        generator.

        Raises:
            InvalidPoseError: the pose is not finite or not free in the current world.
        """
        if not np.all(np.isfinite([x, y, yaw])):
            raise InvalidPoseError(f"reset pose must be finite, got {(x, y, yaw)}")
        if not self.world.is_free(x, y, ROBOT_CLEARANCE_M):
            raise InvalidPoseError(
                f"pose ({x:.3f}, {y:.3f}) is not free in world {self.world.name!r}"
            )
        if seed is not None:
            self._rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._cancel_push()
        d.qpos[0:3] = (x, y, self.params.robot.wheels.radius_m)
        d.qpos[3:7] = (np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0))
        mujoco.mj_step(m, d, nstep=int(round(SETTLE_TIME_S / m.opt.timestep)))
        d.qvel[:] = 0.0
        d.qpos[self._wheel_qpos] = 0.0
        d.time = 0.0
        self._u_applied = np.zeros(2)
        mujoco.mj_forward(m, d)
        if self._sweep is not None:
            self._sweep.restart(0.0)
        self._sweeps = []
        return self.state()

    def _validate(self, u: np.ndarray | list[float] | tuple[float, float]) -> np.ndarray:
        arr = np.asarray(u, dtype=np.float64)
        if arr.shape != (2,):
            raise InvalidCommandError(f"command must have shape (2,), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidCommandError(f"command must be finite, got {arr.tolist()}")
        return arr

    def step(self, u: np.ndarray | list[float] | tuple[float, float]) -> SimState:
        """Advance one control period with ``u`` (2,) held constant, then return the state.

        Raises:
            InvalidCommandError: ``u`` has the wrong shape or is NaN / inf.
            SimDivergedError: the integration became non-finite (MuJoCo reset the data);
                call ``reset`` before stepping again.
        """
        inp = self.params.input
        u_sat = np.clip(self._validate(u), -inp.command_limit(), inp.command_limit())
        m, d = self.model, self.data
        n = self.params.physics.n_substeps
        warnings_before = _divergence_count(d)
        if inp.mode == "torque":
            d.ctrl[self._act] = u_sat
            self._u_applied = u_sat
            self._advance(n, None)
        else:
            omega0 = d.qvel[self._wheel_dof].copy()
            target = np.clip(omega0 + u_sat, -inp.wheel_speed_limit, inp.wheel_speed_limit)
            self._u_applied = target - omega0
            self._advance(n, target)
        mujoco.mj_forward(m, d)
        bad = _divergence_count(d) != warnings_before
        if bad or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise SimDivergedError(f"physics diverged at t={d.time:.3f} s")
        return self.state()

    def _advance(self, n_steps: int, speed_target: np.ndarray | None) -> None:
        """Run ``n_steps`` physics steps; optionally the wheel-speed loop, a push and the
        LiDAR sweep.

        Wheel-speed loop (``speed_target`` given), at the physics rate:
        tau = K (omega* - omega) + b omega, saturated, with K = J_loop / alpha; the damping b
        cancels, so each wheel follows d omega / dt = (omega* - omega) / alpha (DLFO Sec. 5.3)
        while the robot drives straight.
        """
        m, d = self.model, self.data
        sweep = self._sweep if self._lidar_on else None
        if speed_target is None and sweep is None and self._push_steps == 0:
            mujoco.mj_step(m, d, nstep=n_steps)
            return
        lim = self.params.input.torque_limit_nm
        b = self.params.robot.wheels.damping if self.params.input.compensate_damping else 0.0
        for _ in range(n_steps):
            if speed_target is not None:
                w = d.qvel[self._wheel_dof]
                d.ctrl[self._act] = np.clip(self._gain * (speed_target - w) + b * w, -lim, lim)
            if self._push_steps > 0:
                d.xfrc_applied[self._body, :3] = self._push_force
            mujoco.mj_step(m, d)
            if self._push_steps > 0:
                self._push_steps -= 1
                if self._push_steps == 0:
                    self._cancel_push()
            if sweep is not None:
                t0 = time.perf_counter()
                mujoco.mj_kinematics(m, d)  # mj_step leaves poses at the pre-step qpos
                self._sweeps.extend(sweep.advance(d, float(d.time)))
                self.lidar_s += time.perf_counter() - t0

    # ------------------------------------------------------------------ readout
    def state(self) -> SimState:
        """Ground-truth state (see :class:`SimState`); valid after ``reset`` / ``step``."""
        m, d = self.model, self.data
        quat = d.qpos[3:7] / np.linalg.norm(d.qpos[3:7])
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, quat)
        vel = np.empty(6)  # (omega, v), body frame at the body origin
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, self._body, vel, 1)
        return SimState(
            t=float(d.time),
            p=d.qpos[0:3].copy(),
            quat_wxyz=quat.copy(),
            R=rot.reshape(3, 3),
            v=vel[3:6].copy(),
            omega=vel[0:3].copy(),
            wheel_speeds=d.qvel[self._wheel_dof].copy(),
            wheel_angles=d.qpos[self._wheel_qpos].copy(),
            wheel_torques=d.actuator_force[self._act].copy(),
            u_applied=np.array(self._u_applied, dtype=np.float64),
        )

    def scan(self) -> LidarScan:
        """One LiDAR scan from the current pose, points in the sensor frame."""
        t0 = time.perf_counter()
        scan = self._lidar.scan(self.data, self.time)
        self.lidar_s += time.perf_counter() - t0
        return scan

    def pop_sweeps(self) -> list[LidarScan]:
        """Motion-skewed revolutions completed since the last call (``lidar.motion_skew``).

        Each column is fired from the sensor pose at its own time during ``step``; with
        rate 20 Hz and a 0.05 s control period one revolution completes per step. Empty
        when ``motion_skew`` is off.
        """
        out, self._sweeps = self._sweeps, []
        return out

    def sample_start_pose(
        self, rng: np.random.Generator, clearance: float = 1.0
    ) -> tuple[float, float, float]:
        """A random free pose (x, y, yaw) in the current world (see :mod:`dlfo.sim.excitation`)."""
        return sample_start_pose(self.world, rng, clearance=clearance)

