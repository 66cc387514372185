"""Grades from the profile's thresholds, and the profile keys validated on load."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.config import ConfigError, GradeRule, GradingConfig, load_profile
from station.traits.grading import grade

ROOT = Path(__file__).resolve().parents[2]


def test_first_matching_grade_wins_and_nulls_are_not_graded():
    g = GradingConfig(grades=(GradeRule("I", min={"ground_diameter_mm": 4.0}),
                              GradeRule("II", min={"ground_diameter_mm": 3.0}, max={"height_diameter_ratio": 80})),
                      otherwise="cull")
    assert grade({"ground_diameter_mm": 4.2, "height_diameter_ratio": 90}, g, [])["grade"] == "I"
    assert grade({"ground_diameter_mm": 3.5, "height_diameter_ratio": 60}, g, [])["grade"] == "II"
    assert grade({"ground_diameter_mm": 3.5, "height_diameter_ratio": 90}, g, [])["grade"] == "cull"
    r = grade({"ground_diameter_mm": None, "height_diameter_ratio": 60}, g, ["stem too short to skeletonise"])
    assert not r["graded"] and r["text"].startswith("not graded: ground_diameter_mm not measured")
    assert "stem too short" in r["text"] and r["panel"] == "not graded: no diameter"
    # the why is the message about the missing trait, not merely the first one
    r = grade({"ground_diameter_mm": None, "height_diameter_ratio": None}, g,
              ["the stem's lowest point lies 3.0 mm above the measured soil: height, length and ground diameter "
               "are taken down to the soil",
               "ground slice holds 3 stem points (need 8): ground diameter not measured"])
    assert r["reason"] == ("ground_diameter_mm, height_diameter_ratio not measured (ground slice holds 3 stem "
                           "points (need 8): ground diameter not measured)")
    assert r["panel"] == "not graded: no diameter, ratio"
    assert grade({"ground_diameter_mm": 4.2, "height_diameter_ratio": 90}, g, [])["panel"] == "grade I"
    assert grade({}, None, [])["text"] == "not graded: the profile sets no grades"


def test_shipped_profiles_grade_with_example_thresholds():
    for name in ("massoniana-1y.yaml", "millet.yaml"):
        g = load_profile(ROOT / "profiles" / name).traits.grading
        assert g.example and g.grades


@pytest.mark.parametrize("block,expect", [
    ("grades: [{name: I, min: {height_mm: 3}}]", "unknown trait(s) height_mm"),
    ("grades: [{name: I}]", "no thresholds"),
    ("grades: [{name: I, min: {plant_height_mm: 3}}, {name: I, min: {plant_height_mm: 2}}]", "given twice"),
    ("grades: [{name: I, min: {plant_height_mm: tall}}]", "expected a number"),
])
def test_bad_grading_is_named(tmp_path, block, expect):
    text = (ROOT / "profiles/millet.yaml").read_text()
    start = text.index("    grading:")
    end = text.index("      otherwise: cull\n") + len("      otherwise: cull\n")
    bad = text[:start] + f"    grading: {{{block}}}\n" + text[end:]
    (tmp_path / "p.yaml").write_text(bad)
    with pytest.raises(ConfigError) as e:
        load_profile(tmp_path / "p.yaml")
    assert expect in str(e.value) and "traits.grading" in str(e.value)
