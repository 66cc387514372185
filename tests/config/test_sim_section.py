"""The station file's `sim:` section: the simulator's truth kept apart from the real
settings; old files with the simulator keys among them still load, with a warning."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import yaml

from station.config import ConfigDeprecationWarning, ConfigError, load_any, load_station
from station.cli import main

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "profiles" / "station-sim.yaml"


def _old_style(tmp_path, doc=None):
    """The shipped station file written the old way (simulator keys among the real ones)."""
    doc = doc or yaml.safe_load(SIM.read_text())
    st = doc["station"]
    sim = st.pop("sim")
    st["sim_seed"] = 4
    for cam in st["cameras"]:
        for k, v in sim["cameras"][cam["name"]].items():
            cam[f"sim_{k}"] = v
    p = tmp_path / "old.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p, sim


def test_the_sim_section_holds_the_true_lenses():
    st = load_station(SIM)
    assert st.sim.camera("front").distortion == (-0.28, 0.12, 0.0004, -0.0003, 0.0)
    assert st.sim.camera("oblique").principal_offset_px == (-5.0, 2.0)
    assert not any(f.startswith("sim") for f in vars(st.cameras[0]))  # none among the real settings


def test_a_real_station_file_needs_no_sim_section():
    st = load_station(ROOT / "profiles" / "station-genicam-example.yaml")
    assert st.sim.cameras == {} and st.sim.camera(st.cameras[0].name).distortion == (0.0,) * 5


def test_old_keys_still_load_with_a_warning_naming_the_new_place(tmp_path):
    path, sim = _old_style(tmp_path)
    with pytest.warns(ConfigDeprecationWarning) as rec:
        st = load_any(path)
    msgs = [str(w.message) for w in rec]
    assert len(msgs) == 5, msgs  # sim_seed, and two keys of each camera
    assert any(f"{path}:" in m and "station.cameras[0].sim_distortion" in m
               and "sim.cameras.front.distortion" in m for m in msgs), msgs
    assert any("station.sim_seed" in m and "station.sim.seed" in m for m in msgs), msgs
    assert st.sim.seed == 4
    assert st.sim.camera("oblique").principal_offset_px == tuple(sim["cameras"]["oblique"]["principal_offset_px"])
    with pytest.warns(ConfigDeprecationWarning):
        assert st == load_station(path)


def test_an_old_key_and_its_new_place_both_set_is_an_error(tmp_path):
    path, _ = _old_style(tmp_path)
    doc = yaml.safe_load(path.read_text())
    doc["station"]["sim"] = {"cameras": {"front": {"distortion": [0.0] * 5}}}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConfigDeprecationWarning)
        with pytest.raises(ConfigError) as e:
            load_station(path)
    [msg] = e.value.problems
    assert msg.startswith(f"{path}:") and "sim_distortion" in msg and "sim.cameras.front.distortion" in msg


@pytest.mark.parametrize("where, key, path", [
    ("camera", "sim_focal_mm", "station.cameras[0].sim_focal_mm"),  # not a moved key: still unknown
    ("sim", "distorsion", "station.sim.cameras.front.distorsion"),
    ("station", "simulator", "station.simulator"),
])
def test_unknown_keys_stay_errors_naming_file_and_key(tmp_path, capsys, where, key, path):
    doc = yaml.safe_load(SIM.read_text())
    st = doc["station"]
    target = {"camera": st["cameras"][0], "sim": st["sim"]["cameras"]["front"], "station": st}[where]
    target[key] = 1
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(doc, sort_keys=False))
    assert main(["config", "check", str(f)]) != 0
    err = capsys.readouterr().err
    assert f"{f}:" in err and path in err and "unknown key" in err, err


def test_sim_cameras_must_name_cameras_of_the_station(tmp_path):
    doc = yaml.safe_load(SIM.read_text())
    doc["station"]["sim"]["cameras"]["side"] = {"distortion": [0.0] * 5}
    f = tmp_path / "stray.yaml"
    f.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ConfigError, match=r"sim\.cameras: no camera named 'side' in cameras \(cameras: front, oblique\)"):
        load_station(f)


def test_binning_scales_the_true_principal_offset():
    from firmware_sim.station import binned_station, true_intrinsics

    st = load_station(SIM)
    small = binned_station(st, 640, 458)
    assert small.sim.camera("front").principal_offset_px == (2.0, -1.5)
    full, half = true_intrinsics(st, "front"), true_intrinsics(small, "front")
    assert half.cx == pytest.approx(full.scaled(640, 458).cx, abs=1e-6)
