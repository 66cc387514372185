"""`station scan --process` ends by printing what a grower looks at first: the traits and
the grade, or which stage failed and why (read from the stage records under stages/)."""

from __future__ import annotations

import json

from station.commands.scan_cmd import _print_results


def test_traits_and_grade_are_printed(tmp_path, capsys):
    (tmp_path / "traits.json").write_text(json.dumps({
        "stage": "traits", "status": "ok", "plant_height_mm": 161.94, "ground_diameter_mm": 2.921,
        "stem_length_mm": None, "height_diameter_ratio": 55.43,
        "messages": ["stem too short to skeletonise"], "grade": {"text": "grade B (example thresholds)"}}))
    _print_results(tmp_path)
    out = capsys.readouterr().out
    assert "plant_height_mm 161.9" in out and "ground_diameter_mm 2.921" in out
    assert "stem_length_mm" not in out.split("\n")[0]  # null traits are not printed as numbers
    assert "stem too short to skeletonise" in out and "grade: grade B (example thresholds)" in out


def test_a_failed_stage_says_why(tmp_path, capsys):
    (tmp_path / "reconstruction.json").write_text(json.dumps(
        {"stage": "reconstruction", "status": "failed", "error": "quality check: calibration block height +3.4 %"}))
    _print_results(tmp_path)
    out = capsys.readouterr().out
    assert out.strip() == "reconstruction: failed: quality check: calibration block height +3.4 %"
