"""A real tomato cloud from another scanner (tests/data/ipb-tomato-small, MIT, PRBonn
4d_plant_registration): no colour, z up, another density; it loads and segments."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from station.segment import segment_cloud

DATA = Path(__file__).parents[1] / "data" / "ipb-tomato-small" / "03-05_2000.xyz"


def test_a_real_tomato_cloud_segments_without_error():
    P = np.loadtxt(DATA)
    aligned = np.stack([P[:, 0], P[:, 2], -P[:, 1]], axis=1)  # z up -> the station's y up
    for model in ("station", "pointnet2"):
        r = segment_cloud(aligned, None, model=model)
        assert r.labels.shape == (2000,) and set(np.unique(r.labels)) <= {0, 1, 2}
        assert r.info["colour_used"] is False and r.info["points_voted"] == 2000
