"""Cloud cleaning: background colour box, SOR (k = 6), voxels; every step counts."""

import dataclasses

import numpy as np
import pytest

from station.config import load_profile
from station.reconstruct.clean import background_mask, clean_cloud, clean_with_config


def _surface(n, rng):
    """Points on a 100 x 100 mm sheet, a dense cluster SOR must keep."""
    return np.stack([rng.uniform(0, 100, n), rng.uniform(0, 100, n), rng.normal(0, 0.1, n)], 1)


def test_background_box_is_inclusive_and_counted():
    col = np.array([[0, 0, 0], [40, 45, 50], [41, 45, 50], [40, 46, 50], [40, 45, 51], [20, 20, 20], [200, 10, 10]],
                   np.uint8)
    assert background_mask(col).tolist() == [True, True, False, False, False, True, False]
    rng = np.random.default_rng(0)
    pts = _surface(len(col) * 300, rng)
    cols = np.repeat(col, 300, axis=0)
    res = clean_cloud(pts, cols, background_rgb_max=(40, 45, 50))
    bg = res.steps[0]
    assert bg["step"] == "background_colour" and bg["removed"] == 3 * 300
    assert not background_mask(res.colours).any()
    assert res.report()["input"] == len(pts) and res.report()["output"] == len(res.points)


def test_sor_removes_far_outliers_and_reports_them():
    rng = np.random.default_rng(1)
    good = _surface(20_000, rng)
    far = rng.uniform(-200, 300, (200, 3))
    far[:, 2] = np.where(rng.uniform(size=200) < 0.5, -1, 1) * rng.uniform(20, 100, 200)  # off the sheet
    pts = np.concatenate([good, far])
    res = clean_cloud(pts, None, sor_neighbours=6, sor_std_ratio=2.0)
    sor = res.steps[1]
    assert sor["step"] == "statistical_outlier_removal" and sor["neighbours"] == 6
    kept_far = (res.kept >= len(good)).sum()
    assert kept_far <= 5, kept_far
    lost_good = len(good) - (res.kept < len(good)).sum()
    assert lost_good < 0.03 * len(good), lost_good
    assert sor["removed"] == len(pts) - len(res.points)
    assert res.steps[0].get("skipped") == "no colours"


def test_voxel_downsampling_averages_and_counts():
    # 4 points per 1 mm voxel on a 10 x 10 grid
    base = np.stack(np.meshgrid(np.arange(10), np.arange(10), [0]), -1).reshape(-1, 3).astype(float)
    offs = np.array([[0.2, 0.2, 0.2], [0.8, 0.2, 0.2], [0.2, 0.8, 0.8], [0.8, 0.8, 0.8]])
    pts = (base[:, None, :] + offs[None]).reshape(-1, 3)
    col = np.tile(np.array([[100, 60, 200], [120, 80, 220]] * 2, np.uint8), (100, 1))
    res = clean_cloud(pts, col, sor_std_ratio=100.0, voxel_mm=1.0)
    vox = res.steps[-1]
    assert vox["step"] == "voxel_downsample" and vox["removed"] == 300 and len(res.points) == 100
    assert np.allclose(res.points - np.floor(res.points), 0.5)
    assert (res.colours == [110, 70, 210]).all()
    again = clean_cloud(pts, col, sor_std_ratio=100.0, voxel_mm=1.0)
    assert np.array_equal(again.points, res.points)  # deterministic


def test_profile_section_drives_cleaning():
    prof = load_profile("profiles/massoniana-1y.yaml")
    rc = prof.reconstruct
    c = rc.clean
    # one background box for masks and cleaning: reconstruct.background_*_rgb
    assert (rc.background_min_rgb, rc.background_max_rgb, c.sor_neighbours) == ((0, 0, 0), (8, 8, 8), 6)
    rng = np.random.default_rng(2)
    pts = _surface(3000, rng)
    col = np.full((3000, 3), 6, np.uint8)
    col[:1000] = 30  # a shaded needle's colour: kept
    res = clean_with_config(pts, col, c, background=(rc.background_min_rgb, rc.background_max_rgb))
    assert res.steps[0]["removed"] == 2000 and [s["step"] for s in res.steps] == [
        "background_colour", "statistical_outlier_removal"]
    # SOR is off in the profile (it removed only true surface on carved clouds): reported, skipped
    assert not c.sor and res.steps[1]["removed"] == 0 and "skipped" in res.steps[1]
    on = clean_with_config(pts, col, dataclasses.replace(c, sor=True), background=(rc.background_min_rgb,
                                                                                  rc.background_max_rgb))
    assert "skipped" not in on.steps[1]


def test_the_old_cleaning_box_key_must_match_the_one_box(tmp_path):
    from station.config import ConfigError

    text = open("profiles/massoniana-1y.yaml", encoding="utf-8").read()
    base = (text + "  reconstruct:\n    background_max_rgb: [40, 45, 50]\n"
            "    clean:\n      background_rgb_max: [40, 45, 50]\n")
    (tmp_path / "same.yaml").write_text(base, encoding="utf-8")
    assert load_profile(tmp_path / "same.yaml").reconstruct.background_max_rgb == (40, 45, 50)  # an old scan's copy
    (tmp_path / "differ.yaml").write_text(text + "  reconstruct:\n    clean:\n      background_rgb_max: [40, 45, 50]\n",
                                          encoding="utf-8")
    with pytest.raises(ConfigError, match="background_rgb_max.*gone.*reconstruct.background_max_rgb"):
        load_profile(tmp_path / "differ.yaml")


def test_bad_inputs_name_the_problem():
    with pytest.raises(ValueError, match=r"points: expected an \(N,3\)"):
        clean_cloud(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="colours: expected uint8"):
        clean_cloud(np.zeros((5, 3)), np.zeros((5, 3), float))


def test_a_bad_profile_value_names_file_line_and_key(tmp_path):
    from station.config import ConfigError

    text = open("profiles/massoniana-1y.yaml", encoding="utf-8").read()
    text += "  reconstruct:\n    clean:\n      background_rgb_max: [40, 45]\n      sor_neighbours: 0\n"
    p = tmp_path / "bad.yaml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    msg = str(e.value)
    assert "profile.reconstruct.clean.background_rgb_max" in msg or "reconstruct.clean.background_rgb_max" in msg
    assert "sor_neighbours: expected at least 1" in msg and "bad.yaml:" in msg


def test_the_hulls_lid_over_the_soil_goes_and_the_stem_through_it_stays():
    """The visual hull closes the pot with a cap over the rim (no surface of anything);
    lid_points finds it from the rim's radius and the lowest camera's slope, and leaves
    the stem's column, the rim and the tapered wall below it."""
    from station.reconstruct.clean import lid_points

    rng = np.random.default_rng(3)
    R, slope = 45.0, 0.15
    a = rng.uniform(0, 2 * np.pi, 4000)
    rr = R * np.sqrt(rng.uniform(0, 0.8, 4000))
    lid = np.stack([rr * np.cos(a), (R - rr) * slope * rng.uniform(0.2, 1.0, 4000), rr * np.sin(a)], 1)
    lid = lid[np.hypot(lid[:, 0], lid[:, 2]) > 2.5]  # the stem passes through it
    b = rng.uniform(0, 2 * np.pi, 3000)
    y = rng.uniform(0.0, 60.0, 3000)
    stem = np.stack([1.5 * np.cos(b), y, 1.5 * np.sin(b)], 1)
    c = rng.uniform(0, 2 * np.pi, 3000)
    wy = rng.uniform(-80.0, 0.0, 3000)
    wall = np.stack([(R + wy * 0.1) * np.cos(c), wy, (R + wy * 0.1) * np.sin(c)], 1)  # tapers inwards
    rim = np.stack([R * np.cos(c), np.zeros(3000), R * np.sin(c)], 1)
    pts = np.concatenate([lid, stem, wall, rim])
    is_lid, info = lid_points(pts, R, slope)
    n = len(lid)
    assert is_lid[:n].mean() > 0.97
    assert not is_lid[n:].any()
    assert info["stem_column_radius_mm"] < 3.0


def test_a_grass_fan_above_the_cap_does_not_keep_a_disc_of_lid():
    """A grass's leaves spread from just above the cap, so the stem's column found there is
    a dozen millimetres wide; inside it the cap's flat, up-facing top is still lid, while
    the culm's wall (facing sideways) stays."""
    from station.reconstruct.clean import lid_points

    rng = np.random.default_rng(4)
    R, slope = 45.0, 0.15
    top = R * slope + 1.0
    a = rng.uniform(0, 2 * np.pi, 6000)
    rr = R * np.sqrt(rng.uniform(0, 0.8, 6000))
    lid = np.stack([rr * np.cos(a), (R - rr) * slope * rng.uniform(0.2, 1.0, 6000), rr * np.sin(a)], 1)
    lid = lid[np.hypot(lid[:, 0], lid[:, 2]) > 1.5]
    b = rng.uniform(0, 2 * np.pi, 2000)
    culm = np.stack([1.5 * np.cos(b), rng.uniform(0.0, 40.0, 2000), 1.5 * np.sin(b)], 1)
    # leaves leaving the culm just above the cap: points out to 12 mm in the band above it
    f = rng.uniform(0, 2 * np.pi, 2000)
    fr = rng.uniform(1.5, 12.0, 2000)
    fan = np.stack([fr * np.cos(f), top + 0.5 + 0.8 * (fr - 1.5), fr * np.sin(f)], 1)
    pts = np.concatenate([lid, culm, fan])
    up = np.tile([0.0, 1.0, 0.0], (len(lid), 1))
    side = np.stack([np.cos(b), np.zeros_like(b), np.sin(b)], 1)
    fan_n = np.tile([0.0, 0.6, 0.8], (len(fan), 1))
    normals = np.concatenate([up, side, fan_n])
    in_column = np.hypot(lid[:, 0], lid[:, 2]) < 10.0
    # without normals the wide column keeps the lid inside it
    is_lid0, info0 = lid_points(pts, R, slope)
    assert info0["stem_column_radius_mm"] > 8.0
    assert not is_lid0[: len(lid)][in_column].any()
    is_lid, info = lid_points(pts, R, slope, normals=normals)
    n = len(lid)
    assert is_lid[:n].mean() > 0.97 and is_lid[:n][in_column].mean() > 0.97
    assert not is_lid[n:].any()  # culm and leaves stay
    assert info["column_cap_points"] > 0
