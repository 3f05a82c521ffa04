#!/usr/bin/env bash
# Run a command with the ROS 2 environment the ROS 2 bridge needs, e.g. from dlfo@.service:
#   deploy/systemd/ros2-env.sh .venv/bin/dlfo launch deploy/profiles/robot.yaml
#
# - ROS_SETUP (e.g. /opt/ros/jazzy/setup.bash): an installed ROS 2 is sourced first. Use it
#   with a venv made from that ROS 2's own Python (--system-site-packages, no ros2 extra),
#   for an RMW the PyPI packages do not have, such as rmw_zenoh_cpp.
# - Without it, ROS 2 comes from the venv (the ros2 extra): its libraries are put on the
#   loader path, which rclpy needs before the process starts.
# ROS_DOMAIN_ID and RMW_IMPLEMENTATION pass through (set them in /etc/default/dlfo).
set -eo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${DLFO_VENV:-$here/../../.venv}"
if [[ -n "${ROS_SETUP:-}" ]]; then
    if [[ ! -f "$ROS_SETUP" ]]; then
        echo "ros2-env.sh: ROS_SETUP=$ROS_SETUP does not exist" >&2
        exit 1
    fi
    # shellcheck disable=SC1090
    source "$ROS_SETUP"
fi
if [[ -f "$venv/lib/librcl.so" ]]; then
    venv="$(cd "$venv" && pwd)"
    export LD_LIBRARY_PATH="$venv/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
fi
exec "$@"
