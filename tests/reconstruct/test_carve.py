"""Silhouette carving on a sphere seen by analytic pinhole cameras (exact masks)."""

from __future__ import annotations

import numpy as np
import pytest

from station.camera_model import CameraModel, Intrinsics, Pose
from station.reconstruct.carve import CarveError, GridSpec, Silhouette, carve

R_SPHERE = 20.0


def _cameras(n=8, size=(200, 160)):
    intr = Intrinsics(size[0], size[1], 400.0, 400.0, (size[0] - 1) / 2, (size[1] - 1) / 2)
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = (300 * np.sin(a), 60.0 * (k % 2), 300 * np.cos(a))
        cams.append(CameraModel(intr, Pose.look_at(eye, (0.0, 0.0, 0.0))))
    return cams


def _sphere_mask(cam: CameraModel, r=R_SPHERE, hole=None) -> np.ndarray:
    w, h = cam.intrinsics.width, cam.intrinsics.height
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    o, d = cam.rays(np.stack([uu.ravel(), vv.ravel()], 1).astype(float))
    t = -(o * d).sum(1)
    dist = np.linalg.norm(o + t[:, None] * d, axis=1)
    m = (dist <= r).reshape(h, w)
    if hole is not None:
        u, v = cam.project(np.zeros((1, 3)))[0]
        m[int(round(v)) - hole:int(round(v)) + hole + 1, int(round(u)) - hole:int(round(u)) + hole + 1] = False
    return m


@pytest.fixture(scope="module")
def views():
    cams = _cameras()
    return cams, [Silhouette.from_camera(c, _sphere_mask(c), f"cam{k}") for k, c in enumerate(cams)]


GRID = GridSpec((-40.0, -40.0, -40.0), (40.0, 40.0, 40.0), 1.0)


def test_sphere_hull_contains_the_sphere_and_little_more(views):
    cams, sils = views
    res = carve(sils, GRID, rule="centre")
    cells = res.all_cells()
    assert len(cells) == res.count() == res.info["voxels"]
    c = res.centres(cells)
    r = np.linalg.norm(c, axis=1)
    vol = len(cells) * 1.0
    true = 4 / 3 * np.pi * R_SPHERE ** 3
    assert true * 0.97 < vol < true * 1.25  # the hull of 8 views is a bit larger than the sphere
    assert r.max() < R_SPHERE * 1.3
    # nothing of the sphere is lost: every lattice centre inside it is kept
    k = np.arange(-40, 40)
    g = (np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3) + 0.5)
    inner = g[np.linalg.norm(g, axis=1) < R_SPHERE - 0.5].astype(np.int64)
    assert res.occupied(np.floor(inner).astype(np.int64)).all()
    # the interior never went down to 1 mm: most of the volume was settled at coarse levels
    assert len(res.cells) < 0.5 * len(cells)


def test_surface_cells_lie_on_the_hull_boundary(views):
    cams, sils = views
    res = carve(sils, GRID, rule="centre")
    surf, faces = res.surface()
    assert len(surf) > 0 and (faces > 0).all()
    r = np.linalg.norm(res.centres(surf), axis=1)
    assert r.min() > R_SPHERE - 2.0
    # every kept cell neighbouring an empty cell is on the surface, and none deep inside is
    assert len(surf) < 0.6 * len(res.cells) + 1


def test_footprint_rule_keeps_at_least_what_the_centre_rule_keeps(views):
    cams, sils = views
    centre = carve(sils, GRID, rule="centre")
    foot = carve(sils, GRID, rule="footprint")
    tol = carve(sils, GRID, rule="centre", tolerance_px=1.0)
    assert centre.count() < tol.count() < foot.count() * 1.2
    assert foot.occupied(centre.all_cells()).all()
    assert tol.occupied(centre.all_cells()).all()


def test_one_mask_with_a_hole_cuts_the_sphere_unless_one_miss_is_allowed(views):
    cams, sils = views
    holed = list(sils)
    holed[0] = Silhouette.from_camera(cams[0], _sphere_mask(cams[0], hole=3), "holed")
    centre_cell = np.zeros((1, 3), np.int64)
    strict = carve(holed, GRID, rule="centre")
    assert not strict.occupied(centre_cell)[0]
    lenient = carve(holed, GRID, rule="centre", allowed_misses=1)
    assert lenient.occupied(centre_cell)[0]
    assert lenient.info["allowed_misses"] == 1


def test_generic_projection_callable_matches_the_camera_path(views):
    cams, sils = views
    generic = [Silhouette(s.full_mask(), c.project, s.name) for s, c in zip(sils, cams)]
    a = carve(sils, GRID, rule="footprint")
    b = carve(generic, GRID, rule="footprint")
    assert abs(a.count() - b.count()) <= 0.002 * a.count()


def test_outside_the_image_carves_or_keeps_as_asked():
    cams = _cameras()
    # a narrow camera that sees only the middle of the box
    narrow = CameraModel(Intrinsics(20, 20, 400.0, 400.0, 9.5, 9.5), cams[0].pose)
    sils = [Silhouette.from_camera(c, _sphere_mask(c), f"cam{k}") for k, c in enumerate(cams[1:])]
    carve_out = carve(sils + [Silhouette.from_camera(narrow, np.ones((20, 20), bool), "narrow")], GRID)
    keep_out = carve(sils + [Silhouette.from_camera(narrow, np.ones((20, 20), bool), "narrow", outside="keep")], GRID)
    assert carve_out.count() < 0.5 * keep_out.count()


def test_bad_inputs_are_named():
    cams = _cameras(1)
    with pytest.raises(CarveError, match="no silhouettes"):
        carve([], GRID)
    with pytest.raises(CarveError, match="voxel_mm"):
        GridSpec((0, 0, 0), (1, 1, 1), 0.0)
    with pytest.raises(CarveError, match="hi"):
        GridSpec((0, 0, 0), (1, -1, 1), 0.1)
    with pytest.raises(CarveError, match="mask is 10x10"):
        Silhouette.from_camera(cams[0], np.ones((10, 10), bool), "small")
    s = Silhouette.from_camera(cams[0], _sphere_mask(cams[0]), "ok")
    with pytest.raises(CarveError, match="rule"):
        carve([s], GRID, rule="bbox")
    with pytest.raises(CarveError, match="allowed_misses"):
        carve([s], GRID, allowed_misses=1)


def test_empty_masks_carve_everything():
    cams = _cameras(4)
    sils = [Silhouette.from_camera(c, np.zeros((160, 200), bool)) for c in cams]
    res = carve(sils, GRID)
    assert res.count() == 0 and len(res.surface()[0]) == 0
