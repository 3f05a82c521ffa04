# The services `dlfo demo` (`make demo`) runs, in simulation. The demo itself chooses a
# free router endpoint, writes the recording into its run folder (recorder.output), and
# with `--robot ros2` runs the ROS 2 bridge and the stand-in Jackal instead of sim_robot.
# The controller starts on its own here: the demo's phases drive the robot through it.
services:
  - name: recorder
    service: recorder
  - name: sim_robot
    service: sim_robot
  - name: lidar_ingest
    service: lidar_ingest
  - name: registration
    service: registration
  - name: learner
    service: learner
  - name: controller
    service: controller
