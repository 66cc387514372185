"""Configs that are not text, too big, or ambiguous: refused with the file's name and line."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from station.cli import main
from station.config import ConfigError, load_any, load_profile
import station.schema

ROOT = Path(__file__).resolve().parents[2]
PROFILE = ROOT / "profiles" / "massoniana-1y.yaml"
MAX_CONFIG_BYTES = getattr(station.schema, "MAX_CONFIG_BYTES", 1 << 20)


def test_non_utf8_file_is_named_with_its_line_and_later_files_are_still_checked(tmp_path):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(b"profile:\n  name: Kiefer\n  description: F\xf6hre\n  species: massoniana\n")
    r = subprocess.run([sys.executable, "-m", "station.cli", "config", "check", str(bad), str(PROFILE)],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1, r
    assert "Traceback" not in r.stderr, r.stderr
    assert f"{bad}:3:" in r.stderr and "UTF-8" in r.stderr, r.stderr
    assert f"{PROFILE}: ok" in r.stdout, r.stdout  # the next file was checked


def test_station_scan_names_a_non_utf8_profile(tmp_path):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(b"profile:\n  name: F\xf6hre\n  species: massoniana\n")
    r = subprocess.run([sys.executable, "-m", "station.cli", "scan", "--profile", str(bad),
                        "--out", str(tmp_path / "data")], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and f"{bad}:2:" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "data" / "scans").exists()


def test_a_huge_file_is_refused_at_once(tmp_path):
    big = tmp_path / "big.yaml"
    text = PROFILE.read_text() + "  description: |\n" + ("    " + "x" * 95 + "\n") * (MAX_CONFIG_BYTES // 100 + 10)
    big.write_text(text)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as e:
        load_any(big)
    assert time.perf_counter() - t0 < 1.0
    (msg,) = e.value.problems
    assert msg.startswith(f"{big}: too large") and "at most" in msg, msg


def test_a_file_under_the_limit_loads(tmp_path):
    ok = tmp_path / "ok.yaml"
    ok.write_text("profile:\n  name: a\n  species: millet\n  description: " + "x" * 5000 + "\n")
    assert load_profile(ok).description == "x" * 5000


@pytest.mark.parametrize("text, first, second, key", [
    ("profile:\n  name: a\n  species: millet\n  species: massoniana\n", 3, 4, "profile.species"),
    ("profile:\n  name: a\n  species: millet\n  scan:\n    views: 3\n    views: 4\n", 5, 6, "profile.scan.views"),
    ("profile:\n  name: a\n  species: millet\nprofile:\n  name: b\n  species: millet\n", 1, 4, "profile"),
])
def test_duplicate_keys_are_refused_with_both_lines(tmp_path, text, first, second, key):
    p = tmp_path / "dup.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_any(p)
    msg = "\n".join(e.value.problems)
    assert f"{p}:{second}: {key}: duplicate key" in msg and f"line {first}" in msg, msg


def test_duplicate_light_channel_is_refused(tmp_path):
    st = (ROOT / "profiles" / "station-sim.yaml").read_text()
    assert "channels: {left: 0, right: 1, top: 2}" in st
    p = tmp_path / "st.yaml"
    p.write_text(st.replace("channels: {left: 0, right: 1, top: 2}", "channels: {left: 0, left: 1}"))
    with pytest.raises(ConfigError, match=r"station\.lights\.channels\.left: duplicate key"):
        load_any(p)


@pytest.mark.parametrize("value", [".nan", ".inf", "!!python/object:os.system x", "!secret 3"])
def test_a_number_must_be_a_plain_finite_number(tmp_path, value):
    p = tmp_path / "p.yaml"
    p.write_text(f"profile:\n  name: a\n  species: millet\n  settle:\n    threshold_px: {value}\n")
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    assert f"{p}:5: profile.settle.threshold_px: expected a number" in str(e.value), e.value


def test_config_check_on_a_directory_and_a_missing_file(tmp_path, capsys):
    assert main(["config", "check", str(tmp_path), str(tmp_path / "nope.yaml"), str(PROFILE)]) == 1
    c = capsys.readouterr()
    assert f"{tmp_path}: cannot read" in c.err and f"{tmp_path / 'nope.yaml'}: cannot read" in c.err, c.err
    assert f"{PROFILE}: ok" in c.out
