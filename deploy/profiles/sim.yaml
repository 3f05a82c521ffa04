# Everything on one machine, in simulation: `dlfo launch deploy/profiles/sim.yaml`.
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
  - name: view
    service: view
    restart: on-failure
    # no lidar_ingest in this profile: show the raw sweeps (decimated) instead of scans
    set: [view.raw_clouds=true]
