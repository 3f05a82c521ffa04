#!/usr/bin/env bash
# Create the development CA and one certificate per dlfo identity (the two routers and
# every role of the service graph, dlfo.runtime.graph: sim_robot, ros2_bridge, lidar_ingest,
# registration, controller, learner, operator, teleop, recorder, view, tools) in
# deploy/security/pki/, plus a Zenoh client config per identity in
# deploy/security/pki/zenoh/<name>.json5.
#
#   deploy/security/make-dev-pki.sh --host robot.local --host 192.168.1.20
#
# Give every name and address the robot's router is reached by as --host (localhost and
# 127.0.0.1 are always included). Running it again reuses the CA in the folder and
# re-issues the certificates; --service NAME issues only that identity. All arguments are
# passed to `python -m dlfo.runtime.pki` (see --help). Needs the `cryptography` package, no openssl.
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON="${PYTHON:-.venv/bin/python}"
exec "$PYTHON" -m dlfo.runtime.pki "$@"
