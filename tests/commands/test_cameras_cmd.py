"""`station cameras`: the technician's view of a GenTL producer (the real viky.cti stack)."""

import subprocess
import sys

from station.hardware.genicam_camera import genicam_producer_path

STATION = """station:
  name: box
  turntable: {url: /dev/ttyUSB0}
  cameras:
    - {name: front, driver: genicam, cti: %(cti)s, device: "1", width: 400, height: 400,
       focal_mm: 16, pixel_um: 5, position_mm: [0, 170, -1150], look_at_mm: [0, 170, 0]}
    - {name: oblique, driver: genicam, cti: %(cti)s, device: "SN-NOT-THERE", width: 400, height: 400,
       focal_mm: 16, pixel_um: 5, position_mm: [0, 760, -880], look_at_mm: [0, 110, 0]}
"""


def _cameras(*args):
    return subprocess.run([sys.executable, "-m", "station.cli", "cameras", *args],
                          capture_output=True, text=True, timeout=120)


def test_lists_the_producers_devices():
    r = _cameras()
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("model Viky") == 3
    assert "[2] serial 2" in r.stdout


def test_resolves_a_station_files_cameras_and_flags_a_missing_one(tmp_path):
    f = tmp_path / "station.yaml"
    f.write_text(STATION % {"cti": genicam_producer_path()})
    r = _cameras("--station", str(f))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "camera 'front' (device '1'): device [1]" in r.stdout
    assert "camera 'oblique': no device matches selector 'SN-NOT-THERE'" in r.stdout


def test_a_missing_producer_is_a_clear_error(tmp_path):
    r = _cameras(str(tmp_path / "vendor.cti"))
    assert r.returncode == 2 and "vendor.cti" in r.stderr
