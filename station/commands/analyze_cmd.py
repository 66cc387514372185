"""`station analyze CLOUD --units mm|cm|m [--labels FIELD] [--out DIR]`: bring your own cloud.

A cloud from another scanner (PLY, PCD, XYZ / TXT) gets the same reports as a station
scan: traits.json, the skeleton PLYs, traits.png and a results.csv row, in --out. With
--labels the cloud's own per-point labels are used (0 pot or ground, 1 stem, every value
>= 2 one leaf, so per-leaf areas are reported); without, the segmentation model labels
it (station.segment). --up names the cloud's up axis when it is not +y.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

_UP = {"y": None, "+y": None, "-y": np.diag([1.0, -1.0, -1.0]),
       "z": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),  # (x, y, z) -> (x, z, -y)
       "+z": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),
       "-z": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
       "x": np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]]), "+x": np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]]),
       "-x": np.array([[0, 1.0, 0], [-1.0, 0, 0], [0, 0, 1.0]])}


def register(sub) -> None:
    from station.config import DEFAULT_PROFILE

    p = sub.add_parser("analyze", help="traits of a cloud from another scanner (PLY, PCD, XYZ/TXT)")
    p.add_argument("cloud", type=Path, metavar="CLOUD")
    p.add_argument("--units", required=True, choices=("mm", "cm", "m"), help="the cloud's length unit")
    p.add_argument("--labels", metavar="FIELD",
                   help="per-point label field (a PLY property, a PCD field, or a text column: its header "
                        "name, or col3, col4, ... counting from 0): 0 pot/ground, 1 stem, >= 2 one leaf each")
    p.add_argument("--up", default="y", choices=sorted(_UP), help="the cloud's up axis (default y)")
    p.add_argument("--out", type=Path, help="report folder (default: CLOUD's name + _traits beside it)")
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE,
                   help="species profile: leaf area on or off, ground slice, grade thresholds")
    p.add_argument("--model", default="station", help="segmentation model when --labels is not given")
    p.set_defaults(func=_run)


def load_labelled(path: Path, units: str, labels: str | None, up: str = "y", model: str = "station"
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, str]:
    """(points mm with +y up, labels, colours, where the labels came from). Raises ValueError
    with a message naming the file and field."""
    from station.traits.cloud_read import UNITS, read_cloud

    cloud = read_cloud(path)
    pts = cloud.points * UNITS[units]
    if _UP[up] is not None:
        pts = pts @ _UP[up].T
    if not np.all(np.isfinite(pts)):
        bad = int((~np.isfinite(pts).all(axis=1)).sum())
        raise ValueError(f"{path}: {bad} points with non-finite coordinates")
    if labels is not None:
        if labels not in cloud.fields:
            raise ValueError(f"{path}: no per-point field {labels!r} (fields: {', '.join(cloud.fields) or 'none'})")
        lab = np.asarray(cloud.fields[labels], dtype=np.float64)
        if np.any(lab < 0) or np.any(lab != np.round(lab)):
            raise ValueError(f"{path}: field {labels!r}: labels must be whole numbers >= 0 "
                             f"(0 pot/ground, 1 stem, >= 2 one leaf each)")
        return pts, lab.astype(np.int64), cloud.colors, f"field {labels!r} of the file"
    try:
        from station.segment import SegmentationInputError, segment_cloud
    except ImportError as e:
        raise ValueError(f"{path}: no --labels given and no segmentation model in this install ({e}); "
                         f"pass --labels FIELD") from None
    try:
        res = segment_cloud(pts, cloud.colors, model=model)
    except SegmentationInputError as e:
        raise ValueError(f"{path}: segmentation refused the cloud: {e}") from None
    return pts, np.asarray(res.labels, dtype=np.int64), cloud.colors, f"segmentation model {model!r}"


def analyze(cloud: Path, units: str, out: Path, profile, labels: str | None = None, up: str = "y",
            model: str = "station") -> dict:
    from station.atomic import write_json_atomic
    from station.cloud_io import write_ply
    from station.traits.pipeline import analyse
    from station.traits.report import append_results_csv, csv_row, label_colours

    pts, lab, _, source = load_labelled(cloud, units, labels, up, model)
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "segments.ply", pts, label_colours(lab), fields={"label": np.minimum(lab, 255).astype(np.uint8)},
              comments=[f"station analyze: {cloud.name}, labels from {source}, mm, +y up"])
    rec, _ = analyse(pts, lab, out, profile.traits, title=f"{cloud.name}  ({profile.name})")
    rec = {"stage": "traits", "source": {"cloud": cloud.name, "units": units, "up": up, "labels": source},
           **rec}
    rec["outputs"] = ["segments.ply", *rec["outputs"], "traits.json", "results.csv"]
    write_json_atomic(out / "traits.json", rec)
    append_results_csv(out / "results.csv", csv_row({"scan_id": cloud.name, "plant_id": cloud.stem,
                                                      "species": profile.species, "profile": profile.name,
                                                      "scan_path": str(cloud)}, rec, rec["grade"]))
    return rec


def _run(args) -> int:
    from station.config import ConfigError, load_profile
    from station.traits.cloud_read import CloudReadError

    try:
        profile = load_profile(args.profile)
    except ConfigError as e:
        print(f"analyze: {e}", file=sys.stderr)
        return 2
    out = args.out or args.cloud.with_name(args.cloud.stem + "_traits")
    try:
        rec = analyze(args.cloud, args.units, out, profile, args.labels, args.up, args.model)
    except (CloudReadError, ValueError) as e:
        print(f"analyze: {e}", file=sys.stderr)
        return 2
    for k in ("plant_height_mm", "ground_diameter_mm", "stem_length_mm", "height_diameter_ratio", "leaf_area_mm2"):
        if k in rec:
            print(f"{k:>24}: {rec[k] if rec[k] is not None else 'not measured'}")
    print(f"{'grade':>24}: {rec['grade']['text']}")
    for m in rec["messages"]:
        print(f"{'':>26}{m}")
    print(f"reports in {out}")
    return 0
