"""Real data: the PhenoArch cabin's maize plant (12 side views + top view, its calibration).

Source: openalea/phenomenal test/data/plant_1 (CeCILL-C; tests/data/phenoarch/). Carved
at 16 mm from all 13 views with no tolerance, the station's carving must agree with the
cabin software's own strict all-views carving (4,311 voxels). Only its count is known;
its looser stored result (voxels/16.npz: one view may disagree, plus voxels for the
widest view's uncovered silhouette) must contain every voxel the strict rule keeps.
"""

from __future__ import annotations

import numpy as np
import pytest
from phenoarch_data import DATA, STRICT_16MM_VOXELS, load_silhouettes

from station.reconstruct.carve import GridSpec, carve

BOX = GridSpec((-2048.0,) * 3, (2048.0,) * 3, 16.0)


@pytest.fixture(scope="module")
def silhouettes():
    return load_silhouettes()


def test_the_calibration_puts_the_axis_where_the_readme_says(silhouettes):
    side = [s for s in silhouettes if s.name.startswith("side/")]
    assert len(side) == 12 and len(silhouettes) == 13
    for s in side:  # README: about (1021.6, 1261.7) with pixel centres at +0.5
        u, v = s.project(np.zeros((1, 3)))[0]
        assert abs(u + 0.5 - 1021.6) < 0.3 and abs(v + 0.5 - 1261.7) < 0.3


def test_strict_16mm_carving_matches_phenomenal(silhouettes):
    res = carve(silhouettes, BOX, rule="footprint", tolerance_px=0.0)
    ours = res.all_cells()
    n = len(ours)
    assert abs(n - STRICT_16MM_VOXELS) <= 0.01 * STRICT_16MM_VOXELS
    # IoU with a strict carving of the same count: |A & B| >= |A| - |A - stored|; every voxel
    # of ours lies in Phenomenal's looser stored result
    stored = np.load(DATA / "voxels" / "16.npz")
    idx = np.argwhere(stored["image"])
    centres = stored["world_coordinate"] + idx * float(stored["voxels_size"])
    theirs = set(map(tuple, np.round(centres).astype(np.int64)))
    mine = set(map(tuple, np.round(res.centres(ours)).astype(np.int64)))
    assert mine <= theirs
    assert len(mine) / len(theirs) > 0.6
    # the same lattice: centres at odd multiples of half the voxel
    assert np.all(np.mod(res.centres(ours), 16.0) == 8.0)


def test_one_allowed_miss_moves_towards_the_stored_looser_result(silhouettes):
    strict = carve(silhouettes, BOX).count()
    lenient = carve(silhouettes, BOX, allowed_misses=1).count()
    stored = int(np.load(DATA / "voxels" / "16.npz")["image"].sum())
    assert strict < lenient <= stored
