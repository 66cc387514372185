"""The systemd unit files: the keys that make the services safe and supervised.

The units are parsed as systemd reads them (repeated keys accumulate), and checked with
`systemd-analyze verify` (scripts/setup.sh installs it; where it is missing that test
is skipped with the reason in the summary, never passed unverified).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[1] / "systemd"


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    sections: dict[str, dict[str, list[str]]] = {}
    cur = None
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            cur = sections.setdefault(line[1:-1], {})
            continue
        assert cur is not None and "=" in line, f"{path.name}:{n}: not 'Key=value' inside a section: {raw!r}"
        k, v = line.split("=", 1)
        cur.setdefault(k.strip(), []).append(v.strip())
    return sections


def one(sec: dict, key: str) -> str:
    assert key in sec, f"missing {key}"
    return sec[key][-1]


COMMON = {"User": "station", "Group": "station", "Restart": "on-failure", "StateDirectory": "station",
          "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes", "NoNewPrivileges": "yes",
          "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes", "ProtectControlGroups": "yes",
          "RestrictAddressFamilies": "AF_UNIX", "KillSignal": "SIGTERM"}


def test_daemon_unit():
    u = parse_unit(UNITS / "station.service")
    s = u["Service"]
    for k, v in {**COMMON, "Type": "notify", "NotifyAccess": "main", "WatchdogSec": "10",
                 "SupplementaryGroups": "dialout", "RuntimeDirectory": "station",
                 "RuntimeDirectoryMode": "0700", "TimeoutStopSec": "30", "DevicePolicy": "closed",
                 "Environment": "STATION_SOCKET=/run/station/station.sock"}.items():
        assert one(s, k) == v, k
    allowed = {d.split()[0] for d in s["DeviceAllow"]}
    assert {"char-ttyUSB", "char-ttyACM", "char-usb_device"} <= allowed
    assert one(s, "ExecStart").split()[:3] == ["/usr/bin/env", "station", "run"]
    assert "multi-user.target" in one(u["Install"], "WantedBy")


def test_worker_unit():
    s = parse_unit(UNITS / "station-worker.service")["Service"]
    for k, v in {**COMMON, "Type": "simple", "Nice": "10", "PrivateDevices": "yes"}.items():
        assert one(s, k) == v, k
    assert "DeviceAllow" not in s and "SupplementaryGroups" not in s  # no hardware access
    assert one(s, "ExecStart").split()[:3] == ["/usr/bin/env", "station", "worker"]


def test_sysusers_creates_the_user_in_dialout():
    rows = [ln.split() for ln in (UNITS / "station.sysusers.conf").read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]
    assert ["u", "station"] == rows[0][:2] and ["m", "station", "dialout"] in rows


@pytest.mark.parametrize("unit", ["station.service", "station-worker.service"])
def test_systemd_analyze_verify(unit, tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:  # scripts/setup.sh installs it (Debian package systemd); say so when it is not there
        pytest.skip("systemd-analyze is not installed (apt-get install systemd): the unit was not verified")
    shutil.copy(UNITS / unit, tmp_path / unit)
    r = subprocess.run([tool, "verify", str(tmp_path / unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr


def test_systemd_analyze_verify_can_fail(tmp_path):
    """Positive control: the verifier the test above relies on refuses a broken unit."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    bad = tmp_path / "broken.service"
    bad.write_text("[Service]\nType=notify\nExecStart=relative/path\nRestart=sometimes\n")
    r = subprocess.run([tool, "verify", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 or r.stderr.strip()
