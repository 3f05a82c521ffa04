# The robot, secured (mutual TLS + access control): `dlfo launch deploy/profiles/robot.yaml`
# from the repository root, after `deploy/security/make-dev-pki.sh` (see README, "Secure
# robot + workstation deployment"). Services run in client mode: every message passes the
# router, where the access-control list of deploy/zenoh/robot-secure.json5 is enforced.
router:
  config: deploy/zenoh/robot-secure.json5
  listen: [tls/0.0.0.0:7448]
set:
  - bus.mode=client
  - bus.connect=[tls/127.0.0.1:7448]
  - controller.allow_oracle=false  # the oracle is the simulator's true model
services:
  # The robot's ROS 2 side (clouds, wheel states, odometry, e-stop in; twists out): the
  # ros2_bridge section holds its names (default: a Jackal, namespace /j100_0000).
  - name: ros2_bridge
    service: ros2_bridge
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/ros2_bridge.json5]
  - name: lidar_ingest
    service: lidar_ingest
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/lidar_ingest.json5]
  - name: registration
    service: registration
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/registration.json5]
  - name: controller
    service: controller
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/controller.json5]
  - name: recorder
    service: recorder
    restart: on-failure
    set:
      - bus.zenoh_config=deploy/security/pki/zenoh/recorder.json5
      - recorder.output=out/robot.mcap
