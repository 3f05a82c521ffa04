# Everything on one machine, in simulation: `dlfo launch deploy/profiles/sim.yaml`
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
