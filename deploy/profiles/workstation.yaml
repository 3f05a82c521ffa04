# The workstation, secured: `dlfo launch deploy/profiles/workstation.yaml` from the
# repository root. Its router serves local clients on tls/127.0.0.1:7448 and connects to
# the robot's router: first replace ROBOT_ADDRESS in deploy/zenoh/workstation-secure.json5
# (see README, "Secure robot + workstation deployment").
#
# The live view (dlfo view, the `view` service below) serves Foxglove on
# ws://127.0.0.1:8765 with its own identity (it commands nothing); it shows the
# robot's filtered scans, not its raw sweeps, to spare the link.
#
# Tools (dlfo status / echo / topics / record) are run by hand against this router with
# the `tools` identity, which may read everything but cannot command the robot or publish
# models; `dlfo teleop` uses the `teleop` identity, which may drive:
#   dlfo status --set bus.mode=client --set bus.connect=[tls/127.0.0.1:7448] \
#     --set bus.zenoh_config=deploy/security/pki/zenoh/tools.json5
router:
  config: deploy/zenoh/workstation-secure.json5
  listen: [tls/127.0.0.1:7448]
set:
  - bus.mode=client
  - bus.connect=[tls/127.0.0.1:7448]
services:
  - name: learner
    service: learner
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/learner.json5]
  - name: view
    service: view
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/view.json5]
