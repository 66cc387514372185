"""scripts/bench_recon_accuracy.py: seeds parsed, one row per stage record, the table's cells."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location(
    "bench_recon_accuracy", Path(__file__).resolve().parents[2] / "scripts" / "bench_recon_accuracy.py")
mod = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(mod)


def test_seeds():
    assert mod.parse_seeds("900-904") == [900, 901, 902, 903, 904]
    assert mod.parse_seeds("0,102,110-111") == [0, 102, 110, 111]
    with pytest.raises(SystemExit, match="--seeds"):
        mod.parse_seeds("9x")


def test_a_record_makes_a_row_and_a_table_line():
    rec = {"points": {"clean": 1000, "hidden_stem": 10, "stem_below_rim": 5}, "qc": {"passed": True},
           "accuracy": {"mean_dist_mm": 0.4321, "stem_mean_dist_mm": 0.15, "stem_completeness_1mm": 0.9406,
                        "stem_width_rel_err": 0.019, "height_rel_err": -0.0199, "scale_rel_err": 0.0026}}
    r = mod.row(900, rec)
    assert r["stem_below_rim"] == 5 and r["qc_passed"] is True
    line = mod.format_rows([r]).splitlines()[-1]
    assert line == "| 900 | 0.43 | 0.15 | 94.1 | +1.90 | -1.99 | +0.26 | passed |"
    # a failed reconstruction has no accuracy: dashes, not zeros
    assert mod.format_rows([mod.row(901, {"qc": {"passed": False}})]).splitlines()[-1] == \
        "| 901 | - | - | - | - | - | - | failed |"
