"""`station bench scan`: another --seed draws another batch, and the modes table prints the
figures the issue names (the same numbers as the JSON's "modes")."""

from station.bench import scan as bench_scan
from station.cli import build_parser


def test_seed_draws_the_batch_from_another_part_of_the_population():
    args = build_parser().parse_args(["bench", "scan", "--sim", "--seed", "40"])
    assert args.seed == 40
    a = bench_scan.pick_batch(2, 4, "massoniana", 2.0)
    b = bench_scan.pick_batch(2, 4, "massoniana", 2.0, first_seed=40)
    assert set(a) <= set(range(4)) and set(b) <= set(range(40, 44)) and len(b) == 2


def test_modes_table_has_a_row_per_mode_with_the_issue_s_figures():
    row = {"total_s": 80.0, "limit_s": 77.0, "over_limit": 1.039, "worst_residual_px": 0.3125,
           "views_over_threshold": 3}
    summaries = {"adaptive": row, "predictive": dict(row, total_s=81.0),
                 "shaped": dict(row, identified_freq_rel_err_max=0.028)}
    table = bench_scan.modes_table(summaries, 0.3).splitlines()
    assert table[0].startswith("| mode | total s | limit s | over limit | worst residual px")
    assert "| predictive | 81.0 | 77.0 | 1.04 | 0.312 | 3 |" in table
    assert [r.split("|")[1].strip() for r in table[2:5]] == ["adaptive", "predictive", "shaped"]
    assert "within 2.8 %" in table[-1]


def test_each_mode_s_summary_has_the_keys_the_issue_names():
    from firmware_sim.world.sway import SwayModel

    sm = SwayModel(2.0, 0.06, 0.01)
    view = {"amp_end": 0.2, "amp_cap": 0.01, "img_px_per_mm": 3.0, "img_px_per_mm_end": 3.0}
    run = {"sway": sm, "views": [view] * 3, "move_s": 2.0, "total_s": 6.0, "warnings": 0,
           "phases": {"rotate": 2.0, "settle": 3.0, "capture": 1.0, "write": 0.1}}
    s = bench_scan._summary([run], 1.0, 0.02, 0.05, 3.0, 0.3)
    assert {"total_s", "worst_residual_px", "over_limit", "limit_s", "views_over_threshold"} <= set(s)
    assert s["total_s"] == 6.0 and s["over_limit"] == round(6.0 / s["limit_s"], 3)
    assert s["worst_residual_px"] == round(0.01 * sm.omega * 0.05 * 3.0, 4)
