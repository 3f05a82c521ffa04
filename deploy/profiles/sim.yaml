# Everything on one machine, in simulation: `dlfo launch deploy/profiles/sim.yaml` starts
# the router and every service (recorder, simulated robot, LiDAR ingest, registration,
# learner, controller, live view); then drive it with `dlfo collect`.
# Live view: in Foxglove, open the WebSocket connection ws://127.0.0.1:8765 and import
# deploy/foxglove/dlfo-layout.json (see README, "Live view in Foxglove").
router:
  config: deploy/zenoh/local.json5
set:
  - bus.connect=[tcp/127.0.0.1:7447]
services:
  - name: recorder
    service: recorder
    set: [recorder.output=out/sim.mcap]
  - name: sim_robot
    service: sim_robot
    restart: on-failure
  - name: lidar_ingest
    service: lidar_ingest
    restart: on-failure
  - name: registration
    service: registration
    restart: on-failure
  - name: learner
    service: learner
    restart: on-failure
  - name: controller
    service: controller
    restart: on-failure
    # waits for `activate` on controller/command (the demo, an operator), so that
    # `dlfo collect` can drive the robot first; then follows the learner's pushes
    set: [controller.autostart=false]
  - name: view
    service: view
    restart: on-failure
    # on one machine the link is no concern: show the raw sweeps (decimated) beside the scans
    set: [view.raw_clouds=true]
