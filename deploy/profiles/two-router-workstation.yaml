# The workstation half of the two-router topology on ONE machine (see
# two-router-robot.yaml): its router listens on tls/127.0.0.1:7449 and connects to the
# robot's on tls/127.0.0.1:7448 with the identity router-workstation. The learner and
# the live view (ws://127.0.0.1:8765) run here, each with its own identity.
router:
  config: deploy/zenoh/workstation-secure-local.json5
  listen: [tls/127.0.0.1:7449]
set:
  - bus.mode=client
  - bus.connect=[tls/127.0.0.1:7449]
services:
  - name: learner
    service: learner
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/learner.json5]
  - name: view
    service: view
    restart: on-failure
    set: [bus.zenoh_config=deploy/security/pki/zenoh/view.json5]
