"""Physical constants of the robots dlfo knows about.

Units: SI throughout (m, kg, kg m^2, s, N m). Frames: body frame x forward, y left, z up,
origin at the centre of the wheel axle (one wheel radius above the floor).

The real Clearpath Jackal numbers are those of the DLFO paper (Sec. 5.2): m = 16 kg,
inertia 0.4 I, wheel radius r = 0.098 m, track w = 0.31 m, wheel inertia eta = 0.0458 kg m^2,
wheel speed loop time constant alpha = 0.147 s.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Wheel radius of a Clearpath Jackal [m].
JACKAL_WHEEL_RADIUS_M = 0.098
#: Distance between the left and right wheel contact points [m].
JACKAL_TRACK_M = 0.31
#: Nominal total mass [kg] (paper).
JACKAL_MASS_KG = 16.0
#: Nominal rotational inertia, isotropic [kg m^2] (paper: 0.4 I).
JACKAL_INERTIA_KGM2 = 0.4
#: Effective wheel inertia used by the paper's Delta-omega input map [kg m^2].
JACKAL_WHEEL_INERTIA_KGM2 = 0.0458
#: Time constant of the Jackal's wheel-speed closed loop [s] (paper).
JACKAL_WHEEL_TIME_CONSTANT_S = 0.147
#: Nominal viscous damping of one wheel joint [N m s/rad] (the paper's dissipation 0.1 I).
JACKAL_WHEEL_DAMPING_NMS = 0.1
#: Lateral and vertical body damping standing in for the no-slip contact constraint [N s/m].
JACKAL_CONSTRAINT_DAMPING_NSPM = 320.0
#: Roll and pitch body damping (suspension) [N m s/rad].
JACKAL_TILT_DAMPING_NMS = 1.0
#: Standard gravity [m/s^2].
GRAVITY_M_S2 = 9.81
#: A Clearpath Jackal's wheel joints (ROS 2 joint_states names), front then rear, per side.
JACKAL_LEFT_WHEEL_JOINTS = ("front_left_wheel_joint", "rear_left_wheel_joint")
JACKAL_RIGHT_WHEEL_JOINTS = ("front_right_wheel_joint", "rear_right_wheel_joint")


def twist_of_wheels(omega_left: float, omega_right: float, wheel_radius_m: float,
                    track_m: float) -> tuple[float, float]:
    """Differential drive, no slip: wheel speeds [rad/s] -> body twist (v_x [m/s], omega_z
    [rad/s]) = (r (w_R + w_L) / 2, r (w_R - w_L) / b), r the wheel radius, b the track [m]."""
    r, b = wheel_radius_m, track_m
    return r * (omega_right + omega_left) / 2.0, r * (omega_right - omega_left) / b


def wheels_of_twist(v_x: float, omega_z: float, wheel_radius_m: float,
                    track_m: float) -> tuple[float, float]:
    """Inverse of :func:`twist_of_wheels`: body twist (v_x [m/s], omega_z [rad/s]) -> wheel
    speeds (left, right) = ((v - omega b / 2) / r, (v + omega b / 2) / r) [rad/s]."""
    r, b = wheel_radius_m, track_m
    return (v_x - omega_z * b / 2.0) / r, (v_x + omega_z * b / 2.0) / r


@dataclass(frozen=True)
class DiffDriveGeometry:
    """Geometry of a differential-drive base.

    Attributes:
        wheel_radius_m: wheel radius r [m].
        track_m: lateral distance w between the two wheel contact points [m].
    """

    wheel_radius_m: float = JACKAL_WHEEL_RADIUS_M
    track_m: float = JACKAL_TRACK_M

    def wheel_to_body(self, omega_left: float, omega_right: float) -> tuple[float, float]:
        """Wheel speeds [rad/s] -> body twist (v_x [m/s], omega_z [rad/s]) under no slip."""
        return twist_of_wheels(omega_left, omega_right, self.wheel_radius_m, self.track_m)

    def body_to_wheel(self, v_x: float, omega_z: float) -> tuple[float, float]:
        """Body twist (v_x [m/s], omega_z [rad/s]) -> wheel speeds (left, right) [rad/s]."""
        return wheels_of_twist(v_x, omega_z, self.wheel_radius_m, self.track_m)
