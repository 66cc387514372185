"""Stage `reconstruction`: the scan's images -> a clean, aligned, metric, coloured cloud.

The thin adapter between the worker and station.reconstruct.pipeline: it runs the
pipeline, writes its outputs atomically under `stages/` (docs/reconstruction.md) and
turns a failed quality check into a failed stage, so that no trait is measured on a
cloud the check refused; the cloud, its pictures and the reasons are written first.

Outputs: cloud_raw.ply (the dense cloud in the plant frame at encoder 0), cloud.ply
(cleaned, in the pot frame: rim centre at the origin, stem along +y, mm), the SfM model
when SfM ran (stages/sfm/sparse/, COLMAP text), cloud_front.png, cloud_side.png and
the stage record stages/reconstruction.json.
"""

from __future__ import annotations

import logging

from station.stages import Stage, StageFailed

log = logging.getLogger(__name__)


def _write_outputs(out, rec) -> list[str]:
    import numpy as np

    from station.atomic import write_bytes_atomic
    from station.cloud_io import write_ply
    from station.reconstruct.render_png import render_png

    write_ply(out / "cloud_raw.ply", rec.raw_points, rec.raw_colors, rec.raw_normals,
              comments=["station reconstruction: dense cloud, plant frame at encoder 0, mm"])
    hidden = rec.hidden_stem if rec.hidden_stem is not None else np.zeros(len(rec.points), np.uint8)
    write_ply(out / "cloud.ply", rec.points, rec.colors, rec.normals, fields={"hidden_stem": hidden},
              comments=["station reconstruction: cleaned, pot frame (rim centre origin, +y up), mm",
                        "hidden_stem 1: bark seen through the needle crown (not a silhouette surface)",
                        "hidden_stem 2: stem below the rim, seen against the soil (not a silhouette surface)"])
    files = ["cloud_raw.ply", "cloud.ply"]
    for view in ("front", "side"):
        write_bytes_atomic(out / f"cloud_{view}.png", render_png(rec.points, rec.colors, view))
        files.append(f"cloud_{view}.png")
    return files


def run(ctx) -> dict:
    from station.reconstruct.pipeline import ReconstructionFailed, reconstruct
    from station.scan.folder import ScanFolderError

    out = ctx.out_dir
    try:
        rec = reconstruct(ctx.folder, out, progress=lambda msg, frac: ctx.log.debug("reconstruction: %s", msg))
    except ReconstructionFailed as e:
        record = dict(e.record)
        record.setdefault("qc", {})
        record["qc"] = {**record["qc"], "passed": False, "reasons": [str(e)]}
        raise StageFailed(str(e), record) from None
    except ScanFolderError as e:  # a calibration copy or the manifest cannot give cameras
        raise StageFailed(str(e), {"qc": {"passed": False, "reasons": [str(e)]}}) from None
    record = rec.record
    record["outputs"] = _write_outputs(out, rec)
    if rec.sfm_dir is not None and rec.sfm_dir.is_dir():
        record["outputs"].append("sfm/")
    record["counts"] = {"points_raw": record["points"]["raw"], "points": record["points"]["clean"]}
    qc = record["qc"]
    if not qc.get("passed", False):
        raise StageFailed("quality check failed: " + "; ".join(qc.get("reasons", [])), record)
    return record


STAGE = Stage("reconstruction", run, "images -> clean, aligned, metric, coloured cloud (stages/cloud.ply)")
