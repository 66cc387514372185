"""Station files and profiles: every shipped file validates; broken ones say where and why."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from station.config import ConfigError, load_any, load_profile, load_station
from station.cli import main

ROOT = Path(__file__).resolve().parents[2]
BAD = Path(__file__).parent / "bad"
SHIPPED = sorted((ROOT / "profiles").glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_file_passes_config_check(path, capsys):
    assert main(["config", "check", str(path)]) == 0
    assert "ok" in capsys.readouterr().out


def test_there_are_profiles_for_both_species_and_a_station():
    kinds = {type(load_any(p)).__name__ for p in SHIPPED}
    assert kinds == {"Profile", "StationConfig"}
    species = {load_profile(p).species for p in SHIPPED if "station" not in p.name}
    assert species == {"massoniana", "millet"}


# file -> (line, key path, words of the expectation)
BROKEN = {
    "profile_wrong_type.yaml": (5, "profile.scan.step_deg", "expected a number, got 'five'"),
    "profile_unknown_key.yaml": (5, "profile.settle.treshold_px", "unknown key"),
    "profile_missing_key.yaml": (2, "profile.name", "missing key"),
    "profile_bad_choice.yaml": (3, "profile.species", "one of 'massoniana', 'millet'"),
    "profile_wrong_length.yaml": (5, "profile.capture.lights", "expected a list"),
    "station_bad_url.yaml": (4, "station.turntable.url", "expected a serial URL"),
    "station_bad_port.yaml": (3, "station.turntable.url", "port 1-65535"),
    "station_genicam_without_cti.yaml": (5, "station.cameras[0]", "needs 'cti'"),
    "station_duplicate_camera.yaml": (2, "station", "names must be unique"),
    "bad_yaml.yaml": (3, "", "not valid YAML"),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_file_names_file_line_key_and_expectation(name, capsys):
    line, key, words = BROKEN[name]
    path = BAD / name
    assert main(["config", "check", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"{path}:{line}" in err, err
    assert key in err and words in err, err


def test_every_broken_fixture_is_in_the_table():
    assert {p.name for p in BAD.glob("*.yaml")} == set(BROKEN)


def test_all_problems_of_a_file_are_reported_at_once(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("profile:\n  name: x\n  species: millet\n  scan: {step_deg: -1, views: 2.5, colour: red}\n")
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    text = str(e.value)
    assert "scan.step_deg: expected at least 0.1" in text
    assert "scan.views: expected an integer, got 2.5" in text
    assert "scan.colour: unknown key" in text
    assert len(e.value.problems) == 3


def test_a_profile_is_not_a_station(tmp_path):
    with pytest.raises(ConfigError, match="top-level key 'station'"):
        load_station(ROOT / "profiles" / "millet.yaml")


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_station(tmp_path / "nope.yaml")


def test_station_camera_models_follow_the_lens():
    st = load_station(ROOT / "profiles" / "station-sim.yaml")
    front = st.camera("front")
    K = front.nominal_intrinsics()
    assert K.fx == pytest.approx(16.0 * 1000 / 5.01)
    # the nominal pose looks at its target: the target projects to the image centre
    import numpy as np
    from station.camera_model import CameraModel
    uv = CameraModel(K, front.nominal_pose()).project(np.array([front.look_at_mm]))
    assert uv[0] == pytest.approx([K.cx, K.cy], abs=1e-6)
    with pytest.raises(KeyError, match="cameras: front, oblique"):
        st.camera("side")


def test_console_script_exit_code():
    r = subprocess.run([sys.executable, "-m", "station.cli", "config", "check", str(BAD / "bad_yaml.yaml")],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "not valid YAML" in r.stderr
