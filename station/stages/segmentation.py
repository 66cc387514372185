"""Stage `segmentation`: stages/cloud.ply -> a pot / stem / leaf label for every point.

The thin adapter between the worker and station.segment: it reads the reconstruction's
cleaned cloud (pot frame, mm), labels it with the shipped station model (onnxruntime),
and writes stages/segments.ply (x y z, the seed's Fig. 7 colours, label), two pictures
(segments_front.png, segments_side.png) and the record stages/segment.json (counts per
class, time, model name and version). docs/segmentation.md.
"""

from __future__ import annotations

import numpy as np

from station.stages import Stage, StageFailed

MODEL = "station"


def segment_folder(out, model: str = MODEL) -> dict:
    """Segment out/cloud.ply into out/segments.ply and its pictures; returns the record."""
    from station.atomic import write_bytes_atomic
    from station.cloud_io import read_ply, write_ply
    from station.reconstruct.render_png import render_png
    from station.segment import CLASS_COLOURS, CLASS_NAMES, SegmentationInputError, segment_cloud

    src = out / "cloud.ply"
    if not src.is_file():
        raise StageFailed(f"{src.name}: missing (the reconstruction stage writes it)")
    try:
        v = read_ply(src)
    except ValueError as e:
        raise StageFailed(str(e)) from None
    pts = np.stack([v["x"], v["y"], v["z"]], axis=1)
    rgb = np.stack([v["red"], v["green"], v["blue"]], axis=1) if {"red", "green", "blue"} <= v.keys() else None
    try:
        res = segment_cloud(pts, rgb, model=model)
    except SegmentationInputError as e:
        raise StageFailed(f"{src.name}: {e}", {"qc": {"passed": False, "reasons": [str(e)]}}) from None
    labels = res.labels
    # the reconstruction's bark flags are carried, not applied: the traits stage adds them
    # to the stem for the skeleton (station/segment/bark.py says why)
    flags = np.asarray(v["hidden_stem"]).astype(np.uint8) if "hidden_stem" in v else None
    hidden = flags > 0 if flags is not None else np.zeros(len(pts), bool)
    colours = CLASS_COLOURS[labels]
    fields = {"label": labels}
    if flags is not None:
        fields["hidden_stem"] = flags
    write_ply(out / "segments.ply", pts.astype(np.float32), colours, fields=fields,
              comments=["station segmentation: label 0 pot, 1 stem, 2 leaf; pot frame, mm",
                        f"model {res.info['model']} {res.info['model_version']}"])
    files = ["segments.ply"]
    for view in ("front", "side"):
        write_bytes_atomic(out / f"segments_{view}.png", render_png(pts, colours, view))
        files.append(f"segments_{view}.png")
    info = res.info
    counts = dict(zip(CLASS_NAMES, map(int, np.bincount(labels, minlength=len(CLASS_NAMES)))))
    return {"model": {"name": info["model"], "version": info["model_version"], "file": info["model_file"]},
            "counts": {**counts, "points": info["points"]},
            "fractions": {n: round(counts[n] / max(info["points"], 1), 4) for n in CLASS_NAMES},
            "hidden_stem": {"points": int(np.count_nonzero(hidden)),
                            "called_stem": int(np.count_nonzero(hidden & (labels == 1)))},
            "inference": {k: info[k] for k in ("passes", "points_per_pass", "points_voted", "normalisation")},
            "time_s": info["time_s"], "outputs": files}


def run(ctx) -> dict:
    return segment_folder(ctx.out_dir)


# The stage's record is stages/segment.json (the name the traits stage reads).
STAGE = Stage("segmentation", run, "cloud.ply -> pot / stem / leaf label per point (stages/segments.ply)",
              record="segment")
