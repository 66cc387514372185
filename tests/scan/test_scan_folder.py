"""ScanFolder: layout, lossless images, manifest records, scan.json, typed errors."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from station.config import load_profile, load_station
from station.scan.folder import ScanFolder, ScanFolderError, find_interrupted, sanitize_plant_id
from station.scan.manifest import ManifestError, sha256_file


def test_create_writes_every_file_and_copies_the_configs(make_scan, station_cfg, profile_cfg):
    f = make_scan(views=4, plant="  PM 2026 017 ")
    assert re.fullmatch(r"\d{8}_PM-2026-017_1", f.path.name)
    assert {p.name for p in f.path.iterdir()} >= {"scan.json", "profile.yaml", "station.yaml",
                                                 "calibration.json", "manifest.jsonl", "images"}
    doc = f.status()
    assert doc["status"] == "scanning" and doc["plant_id"] == "PM-2026-017"
    assert doc["scan_id"] == f.path.name and doc["views"] == 4 and doc["cameras"] == ["front", "oblique"]
    assert doc["profile"] == profile_cfg.name and doc["station"] == station_cfg.name
    assert doc["step_deg"] == profile_cfg.scan.step_deg and doc["ended_at"] is None
    assert doc["calibration"]["ids"] == {"front": "front-cal-1", "oblique": "oblique-cal-1"}
    assert doc["calibration"]["warnings"] == ["front: calibration is 100 days old"]
    # the copies are the exact configs: they load back equal
    assert load_profile(f.path / "profile.yaml") == profile_cfg
    assert load_station(f.path / "station.yaml") == station_cfg
    assert json.loads((f.path / "calibration.json").read_text())["cameras"]["front"]["id"] == "front-cal-1"
    assert f.manifest() == [] and f.first_missing_view() == 0
    assert not list(f.path.parent.glob(".creating-*"))


def test_calibration_ids_given_directly(tmp_path, station_cfg, profile_cfg):
    import time

    f = ScanFolder.create(tmp_path, "C1", profile_cfg, station_cfg,
                          {"ids": {"front": "20261201T101500"}, "warnings": ["oblique: no calibration"],
                           "rms_px": np.float32(0.25)}, time.time(), 2, ["front", "oblique"])
    assert f.status()["calibration"] == {"file": "calibration.json", "ids": {"front": "20261201T101500"},
                                         "warnings": ["oblique: no calibration"]}
    assert json.loads((f.path / "calibration.json").read_text())["rms_px"] == 0.25


def test_same_plant_same_day_gets_the_next_number(make_scan):
    a, b, c = make_scan(plant="X1"), make_scan(plant="X1"), make_scan(plant="X2")
    assert [a.path.name[-4:], b.path.name[-4:], c.path.name[-4:]] == ["X1_1", "X1_2", "X2_1"]


@pytest.mark.parametrize("bad", ["", "   ", "../etc", "a/b", ".hidden", "x" * 65, "p\x00", "é"])
def test_unsafe_plant_ids_are_refused(bad, make_scan):
    with pytest.raises(ValueError, match="plant id"):
        make_scan(plant=bad)


def test_sanitize_keeps_safe_ids():
    assert sanitize_plant_id("A-12_b.3") == "A-12_b.3"
    assert sanitize_plant_id("  bed 4  row 2 ") == "bed-4-row-2"  # runs of spaces become one '-'


@pytest.mark.parametrize("bad", ["P1\nP2", "P1\n", "\nP1", "P1\tP2", "P1\rP2", "P1\x0bP2", "P1\x0cP2",
                                 "P1\x1cP2", "P1\x85P2", "P1\u2028P2", "P1\xa0P2"])
def test_control_and_unicode_space_characters_are_refused_not_turned_into_dashes(bad):
    # issue 13 defect 9: a newline became '-' (str.split() splits on every kind of space)
    with pytest.raises(ValueError, match="plant id"):
        sanitize_plant_id(bad)


@pytest.mark.parametrize("fmt", [True, 1.0, "1", None, 2])
def test_only_the_integer_format_1_is_read(make_scan, fmt):
    # issue 13 defect 7: true and 1.0 compare equal to 1 in Python and were accepted
    f = make_scan()
    doc = json.loads((f.path / "scan.json").read_text())
    doc["format"] = fmt
    (f.path / "scan.json").write_text(json.dumps(doc))
    with pytest.raises(ScanFolderError, match=r"scan\.json: format .* is not supported"):
        ScanFolder.open(f.path)


def test_write_view_is_lossless_and_listed_with_its_hash(make_scan, view_image):
    f = make_scan(views=3)
    img = view_image("front", 1)
    path = f.write_view("front", 1, 5.0, img, {"settle_time_s": 0.8, "residual_motion_px": 0.12,
                                                "settle_warning": False, "encoder_deg": 5.01})
    assert path == f.path / "images/front/view_001.png"
    back = cv2.imread(str(path), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(back, img)  # lossless and RGB order kept
    (rec,) = f.manifest()
    assert rec["camera"] == "front" and rec["view"] == 1 and rec["angle_deg"] == 5.0
    assert rec["image"] == "images/front/view_001.png" and rec["sha256"] == sha256_file(path)
    assert (rec["width"], rec["height"]) == (32, 24) and rec["settle_time_s"] == 0.8
    assert rec["encoder_deg"] == 5.01 and isinstance(rec["time"], float)
    assert f.captured() == {("front", 1)}
    assert f.first_missing_view() == 0


def test_captured_and_first_missing_view_track_every_camera(make_scan, view_image):
    f = make_scan(views=4)
    for v in range(4):
        f.write_view("front", v, v * 5.0, view_image("front", v), {})
    for v in range(2):
        f.write_view("oblique", v, v * 5.0, view_image("oblique", v), {})
    assert f.first_missing_view() == 2
    f.write_view("oblique", 3, 15.0, view_image("oblique", 3), {})
    assert f.first_missing_view() == 2 and f.missing() == [("oblique", 2)]
    f.write_view("oblique", 2, 10.0, view_image("oblique", 2), {})
    assert f.first_missing_view() is None
    # an image whose bytes no longer match its hash is not counted as captured
    (f.path / "images/front/view_000.png").write_bytes(b"not a png")
    assert ("front", 0) not in f.captured() and f.first_missing_view() == 0
    assert ("front", 0) in f.captured(verify_hash=False)


def test_write_view_refuses_bad_arguments(make_scan, view_image):
    f = make_scan(views=2)
    img = view_image("front", 0)
    with pytest.raises(ValueError, match="contradicts the image record: image"):
        f.write_view("front", 0, 0.0, img, {"image": "x.png"})
    with pytest.raises(ValueError, match="contradicts the image record: height, width"):
        f.write_view("front", 0, 0.0, img, {"width": 1280, "height": 916})
    with pytest.raises(ValueError, match="not one of this scan's cameras"):
        f.write_view("side", 0, 0.0, img, {})
    with pytest.raises(ValueError, match="out of range"):
        f.write_view("front", 2, 0.0, img, {})
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        f.write_view("front", 0, 0.0, img.astype(np.float32), {})
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        f.write_view("front", 0, 0.0, img, {"when": object()})
    assert f.manifest() == [] and not (f.path / "images/front/view_000.png").exists()
    # repeating a core field with the same value (frame meta carries width/height) is fine
    f.write_view("front", 0, 0.0, img, {"width": 32, "height": 24, "index": np.int64(7),
                                        "sway_mm": np.array([0.5, -0.25])})
    (rec,) = f.manifest()
    assert (rec["width"], rec["height"], rec["index"], rec["sway_mm"]) == (32, 24, 7, [0.5, -0.25])


def test_set_status_keeps_identity_and_sets_end_time(make_scan, view_image):
    f = make_scan(views=1)
    before = f.status()
    f.write_view("front", 0, 0.0, view_image("front", 0), {})
    f.set_status("incomplete", message="stopped by operator", reason="stop")
    doc = f.status()
    for k in ("plant_id", "profile", "calibration", "started_at", "scan_id", "cameras", "views"):
        assert doc[k] == before[k]
    assert doc["status"] == "incomplete" and doc["ended_at"] >= doc["started_at"]
    assert doc["message"] == "stopped by operator" and doc["captured"] == 1
    with pytest.raises(ValueError, match="plant_id"):
        f.set_status("failed", plant_id="other")
    with pytest.raises(ValueError, match="one of"):
        f.set_status("done")
    f.set_status("scanning")
    assert f.status()["ended_at"] is None


def test_events_journal(make_scan):
    f = make_scan()
    f.append_event({"event": "fault", "message": "turntable stall"})
    f.append_event({"event": "resume", "from_view": 3})
    assert [e["event"] for e in f.events()] == ["fault", "resume"]


def test_open_names_the_bad_file(tmp_path, make_scan):
    with pytest.raises(ScanFolderError, match=r"scan\.json: missing"):
        ScanFolder.open(tmp_path)
    f = make_scan()
    (f.path / "scan.json").write_text('{"format": 1,\n "status": ')
    with pytest.raises(ScanFolderError, match=r"scan\.json: line 2 column"):
        ScanFolder.open(f.path)
    (f.path / "scan.json").write_text('{"format": 1}')
    with pytest.raises(ScanFolderError, match="missing field"):
        ScanFolder.open(f.path)
    (f.path / "scan.json").write_text(json.dumps({
        "format": 1, "scan_id": "x", "plant_id": "x", "status": "scanning", "profile": "p", "station": "s",
        "calibration": {}, "started_at": "yesterday", "views": 2, "cameras": ["front"], "step_deg": 5.0}))
    with pytest.raises(ScanFolderError, match="'started_at' has the wrong type"):
        ScanFolder.open(f.path)
    (f.path / "scan.json").write_text("[1, 2]")
    with pytest.raises(ScanFolderError, match="JSON object"):
        ScanFolder.open(f.path)


def test_manifest_garbage_in_the_middle_is_a_typed_error(make_scan, view_image):
    f = make_scan(views=3)
    f.write_view("front", 0, 0.0, view_image("front", 0), {})
    with open(f.path / "manifest.jsonl", "ab") as fh:
        fh.write(b"\xff\xfe garbage\n")
    f.write_view("front", 1, 5.0, view_image("front", 1), {})
    with pytest.raises(ManifestError, match=r"manifest\.jsonl: line 2 is not JSON"):
        f.manifest()
    (f.path / "manifest.jsonl").write_text('{"camera": "front"}\n')
    with pytest.raises(ManifestError, match="line 1: missing field"):
        f.manifest()
    (f.path / "manifest.jsonl").write_text(
        '{"camera": "front", "view": 0, "image": "../../etc/passwd", "sha256": "x"}\n')
    with pytest.raises(ManifestError, match="inside the scan folder"):
        f.manifest()


def test_find_interrupted_lists_only_scanning_and_skips_junk(tmp_path, make_scan):
    a, b, c = make_scan(plant="A"), make_scan(plant="B"), make_scan(plant="C")
    b.set_status("complete")
    (tmp_path / "scans" / "not-a-scan").mkdir()
    (tmp_path / "scans" / ".creating-x-1-2").mkdir()
    assert [s.path for s in find_interrupted(tmp_path)] == [a.path, c.path]
    assert find_interrupted(tmp_path / "nowhere") == []


from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_JSONISH = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                        lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                        max_leaves=8)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.one_of(st.binary(max_size=300),
                      st.lists(_JSONISH, max_size=4).map(lambda xs: "\n".join(json.dumps(x) for x in xs).encode()),
                      st.integers(1, 5000).map(lambda n: b"[" * n + b"\n{}")))
def test_readers_never_crash_on_garbage(junk, make_scan, tmp_path):
    # one folder for every example (creating one per example is all fsync time)
    found = list((tmp_path / "scans").glob("*_P-1_1"))
    f = ScanFolder(found[0]) if found else make_scan(views=2)
    (f.path / "manifest.jsonl").write_bytes(junk)
    try:
        recs = f.manifest()
        assert all(isinstance(r, dict) for r in recs)
        f.captured()
    except ManifestError as e:
        assert "manifest.jsonl" in str(e)
    (f.path / "scan.json").write_bytes(junk)
    with pytest.raises(ScanFolderError, match=r"scan\.json"):
        f.status()


def test_reprofile_takes_the_processing_sections_and_keeps_the_scanned_copy(make_scan, profile_cfg):
    import dataclasses

    f = make_scan(views=2)
    scanned = (f.path / "profile.yaml").read_bytes()
    assert f.reprofile(profile_cfg) is False  # the same profile: nothing written
    assert not (f.path / "profile.scanned.yaml").exists()
    newer = dataclasses.replace(
        profile_cfg, reconstruct=dataclasses.replace(profile_cfg.reconstruct, hidden_stem=False),
        traits=dataclasses.replace(profile_cfg.traits, ground_slice_mm=4.0),
        scan=dataclasses.replace(profile_cfg.scan, views=profile_cfg.scan.views + 1),
        settle=dataclasses.replace(profile_cfg.settle, max_wait_s=profile_cfg.settle.max_wait_s + 1))
    assert f.reprofile(newer) is True
    now = load_profile(f.path / "profile.yaml")
    assert now.reconstruct.hidden_stem is False and now.traits.ground_slice_mm == 4.0
    # how the images were made stays as scanned
    assert now.scan == profile_cfg.scan and now.settle == profile_cfg.settle and now.capture == profile_cfg.capture
    assert (f.path / "profile.scanned.yaml").read_bytes() == scanned
    # a second change keeps the first copy: profile.scanned.yaml is what capture used
    assert f.reprofile(dataclasses.replace(newer, traits=profile_cfg.traits)) is True
    assert (f.path / "profile.scanned.yaml").read_bytes() == scanned
    assert load_profile(f.path / "profile.yaml").traits == profile_cfg.traits


def test_reprofile_refuses_another_species(make_scan, profile_cfg):
    import dataclasses

    f = make_scan(views=2)
    before = (f.path / "profile.yaml").read_bytes()
    with pytest.raises(ScanFolderError, match=r"profile.yaml: species: the scan is of massoniana"):
        f.reprofile(dataclasses.replace(profile_cfg, species="millet", name="millet"))
    assert (f.path / "profile.yaml").read_bytes() == before and not (f.path / "profile.scanned.yaml").exists()


def test_station_process_profile_refuses_another_species_and_writes_nothing(make_scan, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    f = make_scan(views=2)
    before = (f.path / "profile.yaml").read_bytes()
    r = subprocess.run([sys.executable, "-m", "station.cli", "process", str(f.path), "--only", "verify",
                        "--profile", str(root / "profiles" / "millet.yaml")], capture_output=True, text=True,
                       cwd=root)
    assert r.returncode == 2, r.stderr
    assert "species: the scan is of massoniana, the profile 'millet' is for millet" in r.stderr
    assert (f.path / "profile.yaml").read_bytes() == before and not (f.path / "profile.scanned.yaml").exists()
    assert not (f.path / "stages").exists()  # no stage ran
