"""Stage `contact_sheet`: every view of every camera on one page, to eyeball a scan.

A technician sees at a glance a missing view, a dark frame, a seedling out of the
frame or a ghosted (moving) capture. One block per camera, views in order, each tile
labelled with its view index and angle; missing views are dark tiles.
"""

from __future__ import annotations

import cv2
import numpy as np

from station.atomic import write_bytes_atomic
from station.scan.manifest import latest

THUMB_WIDTH = 160
COLUMNS = 12
LABEL_H = 22
GAP = 2


def _tile(img: np.ndarray | None, w: int, h: int, label: str) -> np.ndarray:
    tile = np.full((h + LABEL_H, w, 3), 40, np.uint8)
    if img is not None:
        tile[LABEL_H:] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    else:
        cv2.line(tile, (0, LABEL_H), (w - 1, h + LABEL_H - 1), (0, 0, 160), 1)
        cv2.line(tile, (w - 1, LABEL_H), (0, h + LABEL_H - 1), (0, 0, 160), 1)
    cv2.putText(tile, label, (3, LABEL_H - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (230, 230, 230) if img is not None else (80, 80, 255), 1, cv2.LINE_AA)
    return np.pad(tile, ((0, GAP), (0, GAP), (0, 0)))


def _decode_flag(rec: dict, thumb_width: int) -> int:
    """Decode at 1/2, 1/4 or 1/8 size when the thumbnail is that much smaller (about 2x faster)."""
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                         (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if int(rec.get("width") or 0) >= factor * thumb_width:
            return flag
    return cv2.IMREAD_COLOR


def run(ctx, thumb_width: int = THUMB_WIDTH, columns: int = COLUMNS) -> dict:
    folder = ctx.folder
    doc = folder.status()
    newest = latest(folder.manifest())
    views, cams = doc["views"], doc["cameras"]
    # tile height from the first image of each camera (cameras may differ in aspect)
    blocks, placed, missing, unreadable = [], 0, [], []
    cols = min(columns, views)
    for cam in cams:
        imgs = {}
        for v in range(views):
            rec = newest.get((cam, v))
            img = cv2.imread(str(folder.path / rec["image"]), _decode_flag(rec, thumb_width)) if rec else None
            if rec and img is None:
                unreadable.append({"camera": cam, "view": v})
            if img is None:
                missing.append({"camera": cam, "view": v})
            imgs[v] = img
        first = next((i for i in imgs.values() if i is not None), None)
        aspect = first.shape[0] / first.shape[1] if first is not None else 0.75
        th = max(1, round(thumb_width * aspect))
        rows = []
        for r0 in range(0, views, cols):
            row = []
            for v in range(r0, r0 + cols):
                if v < views:
                    angle = newest[(cam, v)].get("angle_deg", v * doc["step_deg"]) if (cam, v) in newest else v * doc["step_deg"]
                    row.append(_tile(imgs[v], thumb_width, th, f"{v:03d} {angle:.0f}deg"))
                    placed += imgs[v] is not None
                else:
                    row.append(np.zeros((th + LABEL_H + GAP, thumb_width + GAP, 3), np.uint8))
            rows.append(np.hstack(row))
        header = np.zeros((28, rows[0].shape[1], 3), np.uint8)
        cv2.putText(header, f"{doc['scan_id']}  camera {cam}", (4, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 255, 255), 1, cv2.LINE_AA)
        blocks.append(np.vstack([header, *rows]))
    width = max(b.shape[1] for b in blocks)
    sheet = np.vstack([np.pad(b, ((0, 0), (0, width - b.shape[1]), (0, 0))) for b in blocks])
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise RuntimeError("contact sheet: PNG encoding failed")
    write_bytes_atomic(ctx.out_dir / "contact_sheet.png", buf.tobytes())
    messages = []
    if missing:
        messages.append(f"{len(missing)} view(s) shown as missing")
    if unreadable:
        messages.append(f"{len(unreadable)} listed image(s) could not be read")
    return {"params": {"thumb_width": thumb_width, "columns": cols},
            "output": "stages/contact_sheet.png",
            "counts": {"cameras": len(cams), "views": views, "tiles": placed, "missing": len(missing),
                       "unreadable": len(unreadable)},
            "size": {"width": int(sheet.shape[1]), "height": int(sheet.shape[0])},
            "missing": missing, "messages": messages}


def _stage():
    from station.stages import Stage

    return Stage("contact_sheet", run, "a PNG grid of downscaled views per camera")


STAGE = _stage()
