#!/usr/bin/env bash
# Installs what is needed (scripts/setup.sh) and runs a complete simulated scan end to
# end: the firmware simulator, the synthetic seedling, 72 views with both cameras of the
# default station, then the processing stages that exist. The first run calibrates the
# simulated station (camera, turntable, scale) into demo-scan/calibration/. Output: ./demo-scan/
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/station scan --sim --calibrate --out demo-scan --process "$@"
