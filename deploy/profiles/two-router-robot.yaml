# The robot half of the two-router topology on ONE machine, in simulation, secured as on
# a real robot (mutual TLS, the generated access-control list, every service in client
# mode with its own identity). Start both halves from the repository root, after
# `deploy/security/make-dev-pki.sh`:
#
#   dlfo launch deploy/profiles/two-router-robot.yaml         # router tls/127.0.0.1:7448
#   dlfo launch deploy/profiles/two-router-workstation.yaml   # router tls/127.0.0.1:7449
#
# Then drive it as the operator, from the workstation's router:
#   dlfo collect --set bus.mode=client --set bus.connect=[tls/127.0.0.1:7449] \
#     --set bus.zenoh_config=deploy/security/pki/zenoh/operator.json5
router:
  config: deploy/zenoh/robot-secure.json5
  listen: [tls/127.0.0.1:7448]
set:
  - bus.mode=client
  - bus.connect=[tls/127.0.0.1:7448]
services:
  - name: sim_robot
    service: sim_robot
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/sim_robot.json5]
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
    # waits for `activate` on controller/command (the operator identity only)
    set: [bus.zenoh_config=deploy/security/pki/zenoh/controller.json5, controller.autostart=false]
  - name: recorder
    service: recorder
    restart: on-failure
    set:
      - bus.zenoh_config=deploy/security/pki/zenoh/recorder.json5
      - recorder.output=out/two-router-robot.mcap
