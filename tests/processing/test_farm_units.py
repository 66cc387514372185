"""The farm's systemd units: the right command, network only as far as needed, verified."""

import shutil
import subprocess
from pathlib import Path

import pytest

from farm_rig import ROOT
from station.cli import build_parser

UNITS = ROOT / "systemd"


def service(name: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    section = None
    for line in (UNITS / name).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
        elif section == "[Service]":
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


@pytest.mark.parametrize("unit, argv", [
    ("station-farm-worker@.service", ["worker", "--backend", "celery"]),
    ("station-handover.service", ["handover"]),
])
def test_farm_units_run_the_commands_that_exist(unit, argv):
    s = service(unit)
    cmd = s["ExecStart"][-1].split()
    assert cmd[:2] == ["/usr/bin/env", "station"] and cmd[2:2 + len(argv)] == argv
    # the command line parses (environment references stand for URLs)
    args = [a.replace("${STATION_QUEUE}", "celery+redis://b:6379/0").replace("${STATION_STORAGE}", "/srv/f")
             .replace("%i@%H", "1@host") for a in cmd[2:]]
    build_parser().parse_args(args)
    assert s["User"] == ["station"] and s["ProtectSystem"] == ["strict"] and s["NoNewPrivileges"] == ["yes"]
    assert s["RestrictAddressFamilies"][-1].split() == ["AF_UNIX", "AF_INET", "AF_INET6"]
    assert "DeviceAllow" not in s and s["PrivateDevices"] == ["yes"]


@pytest.mark.parametrize("unit", ["station-farm-worker@.service", "station-handover.service"])
def test_systemd_analyze_verify(unit, tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd): the unit was not verified")
    name = unit.replace("@.", "@1.")
    shutil.copy(UNITS / unit, tmp_path / name)
    r = subprocess.run([tool, "verify", str(tmp_path / name)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
