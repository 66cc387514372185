#!/usr/bin/env bash
# Installs what the station needs on a fresh Debian/Ubuntu machine, idempotently:
# the system libraries that wheels load (open3d: libusb-1.0), systemd-analyze for the
# unit-file tests, redis-server for the farm's tests, a virtual environment in .venv, and
# the package with its test, farm and train extras (torch, CPU build: the suite's smoke
# test trains a tiny model).
# Safe to run again; fast when nothing changed.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1' || need_apt+=(libgomp1)
# systemd-analyze verifies the unit files in the tests (tests/test_systemd_units.py)
command -v systemd-analyze >/dev/null 2>&1 || need_apt+=(systemd)
# the farm's tests start a real Redis broker (tests/processing, docs/processing-farm.md)
command -v redis-server >/dev/null 2>&1 || need_apt+=(redis-server)
if [ ${#need_apt[@]} -gt 0 ]; then
    echo "setup: installing system packages: ${need_apt[*]}" >&2
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv" >&2
    "$PY" -m venv .venv
fi
stamp=.venv/.station-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing the station package and its dependencies into .venv" >&2
    .venv/bin/python -m pip install -q --upgrade pip
    # torch's CPU build where the machine offers it (the train extra's pin torch==2.13.0
    # accepts it; the plain 2.13.0 wheel brings about 4 GB of CUDA libraries)
    .venv/bin/python -m pip install -q 'torch==2.13.0+cpu' 2>/dev/null ||
        echo "setup: no CPU build of torch 2.13.0 offered here; the train extra installs the default one" >&2
    .venv/bin/python -m pip install -q -e '.[dev,farm,train]'
    echo "$want" > "$stamp"
fi
