"""Stage `traits` (after `segmentation`): stages/segments.ply -> the plant's traits.

The thin adapter over station.traits: it reads the labelled cloud the segmentation wrote
(x y z in the pot frame, mm; `label` 0 pot / 1 stem / 2 leaf), measures the seed's
indicators and the leaf area the profile asks for, grades the plant on the profile's
thresholds, and writes skeleton_raw.ply, skeleton_refined.ply, traits.png and (through
run_stage) stages/traits.json; then adds the scan's row to the data directory's
results.csv and its summary to the registry. A cloud without a stem or a pot, or a stem
that cannot be skeletonised, gives null traits with messages, not a failed stage: what
could be measured still is (docs/traits.md).
"""

from __future__ import annotations

import numpy as np

from station.stages import Stage, StageFailed

SEGMENTS = "segments.ply"


def data_dir_of(folder) -> "object | None":
    """The station's data directory: scans live in <data>/scans/<scan>."""
    p = folder.path.resolve()
    return p.parent.parent if p.parent.name == "scans" else None


def _reconstruction_record(stages_dir) -> dict:
    """stages/reconstruction.json, or {} (not there or not readable: a cloud from elsewhere)."""
    import json

    try:
        rec = json.loads((stages_dir / "reconstruction.json").read_text())
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


def soil_level(stages_dir) -> float | None:
    """The soil level the reconstruction measured (reconstruction.json's
    stem_below_rim.soil_y_mm, pot frame), or None (not measured, or no such record)."""
    try:
        v = (_reconstruction_record(stages_dir).get("stem_below_rim") or {}).get("soil_y_mm")
        return float(v) if v is not None else None
    except (ValueError, TypeError, AttributeError):
        return None


def top_cut(stages_dir) -> str | None:
    """Why the plant's top is not in the cloud, or None: reconstruction.json's frame_top
    says the foreground reached the top row of the image in most views of every camera
    (station.reconstruct.pipeline.frame_top_record)."""
    from station.reconstruct.pipeline import views_cut_text

    ft = _reconstruction_record(stages_dir).get("frame_top")
    if not isinstance(ft, dict) or ft.get("plant_top_in_view", True):
        return None
    return (f"the plant is taller than the cameras' field of view (it reaches the top edge of the image in "
            f"{views_cut_text(ft)})")


def run(ctx) -> dict:
    from station.traits.cloud_read import CloudReadError, read_cloud
    from station.traits.pipeline import analyse, summary
    from station.segment.bark import with_bark_evidence
    from station.traits.report import append_results_csv, csv_row

    out = ctx.out_dir
    src = out / SEGMENTS
    if not src.is_file():
        raise StageFailed(f"{src.name} not found: the segmentation stage has not run on this scan",
                          {"messages": [f"stages/{SEGMENTS} missing"]})
    try:
        cloud = read_cloud(src)
    except CloudReadError as e:
        raise StageFailed(str(e), {"messages": [str(e)]}) from None
    if "label" not in cloud.fields:
        raise StageFailed(f"stages/{SEGMENTS} has no 'label' property", {"messages": ["segments without labels"]})
    doc = ctx.folder.status()
    profile = ctx.profile()
    flags = np.asarray(cloud.fields["hidden_stem"]) if "hidden_stem" in cloud.fields else None
    inferred = flags > 0 if flags is not None else None
    # the reconstruction's bark flags say where the stem runs: they join the stem for the skeleton
    labels, bark_added = with_bark_evidence(cloud.fields["label"], flags)
    ground_y = soil_level(out)
    rec, _ = analyse(cloud.points, labels, out, profile.traits,
                     title=f"{doc.get('plant_id')}  {doc.get('scan_id')}  ({profile.name})", inferred=inferred,
                     ground_y=ground_y, top_cut=top_cut(out))
    rec["soil_y_mm"] = ground_y
    rec["bark_flagged_stem_points"] = {"points": int(np.count_nonzero(inferred)) if inferred is not None else 0,
                                       "added_to_stem": bark_added}
    data_dir = data_dir_of(ctx.folder)
    if data_dir is not None:
        meta = {"scan_id": doc.get("scan_id"), "plant_id": doc.get("plant_id"), "species": profile.species,
                "profile": profile.name, "scan_path": f"scans/{ctx.folder.path.name}"}
        append_results_csv(data_dir / "results.csv", csv_row(meta, rec, rec["grade"]))
        rec["results_csv"] = "results.csv"
        try:
            from station.registry import Registry

            reg = Registry(data_dir)
            try:
                reg.record_result(ctx.folder, summary(rec))
            finally:
                reg.close()
        except Exception as e:  # noqa: BLE001 - the index is a convenience; the files are the truth
            ctx.log.warning("registry: cannot record the traits of %s: %s", ctx.folder.path.name, e)
            rec["messages"].append(f"registry not updated: {e}")
    else:
        rec["messages"].append("the scan folder is not under a data directory's scans/: no results.csv row")
    return rec


STAGE = Stage("traits", run, "segments -> stem skeleton, traits, grade, sheet, results.csv (stages/traits.json)")
