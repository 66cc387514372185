"""One labelled cloud -> the traits record and its files (shared by the worker's stage and
`station analyze`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from station.atomic import write_bytes_atomic
from station.traits.grading import grade as grade_of
from station.traits.measure import TraitParams, measure
from station.traits.report import sheet_png, write_skeletons


def params_from_profile(traits_cfg) -> TraitParams:
    if traits_cfg is None:
        return TraitParams()
    return TraitParams(ground_slice_mm=float(traits_cfg.ground_slice_mm), leaf_area=bool(traits_cfg.leaf_area))


def analyse(points: np.ndarray, labels: np.ndarray, out: Path, traits_cfg=None, title: str = "",
            params: TraitParams | None = None, inferred: np.ndarray | None = None,
            ground_y: float | None = None, top_cut: str | None = None) -> tuple[dict, object]:
    """Measure, grade, write skeleton_raw.ply, skeleton_refined.ply and traits.png into `out`.
    `inferred` marks points the reconstruction inferred rather than saw (cloud.ply's
    hidden_stem); `ground_y` the soil level it measured (pot frame, mm); `top_cut` why the
    plant's top is outside the cloud (station.traits.measure.measure). Returns (record
    for traits.json, the Measured)."""
    params = params or params_from_profile(traits_cfg)
    m = measure(points, labels, params, inferred=inferred, ground_y=ground_y, top_cut=top_cut)
    rec = m.record()
    g = grade_of(rec, getattr(traits_cfg, "grading", None), rec["messages"])
    rec["grade"] = g
    rec["params"] = {k: getattr(params, k) for k in params.__dataclass_fields__}
    files = write_skeletons(out, m)
    write_bytes_atomic(out / "traits.png", sheet_png(points, labels, m, g, title))
    rec["outputs"] = files + ["traits.png"]
    return rec, m


def summary(rec: dict) -> dict:
    """What the registry keeps of a traits record: the grade line and the trait values."""
    from station.traits.measure import EXTRA_KEYS, TRAIT_KEYS

    return {"text": rec["grade"]["text"], "panel": rec["grade"].get("panel", rec["grade"]["text"]),
            "grade": rec["grade"]["grade"], "graded": rec["grade"]["graded"],
            "traits": {k: rec.get(k) for k in TRAIT_KEYS + EXTRA_KEYS}, "messages": rec["messages"][:5]}
