# A local router and the recorder: `dlfo launch deploy/profiles/record.yaml`
router:
  config: deploy/zenoh/local.json5
services:
  - name: recorder
    service: recorder
    restart: on-failure
    set: [recorder.output=out/recording.mcap]
