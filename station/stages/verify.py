"""Stage `verify`: the scan is what its manifest says, before anything is computed from it.

Every listed image exists, decodes, has the listed size and sha256; a complete scan has
every (camera, view). Writes stages/verify.json with the counts and each problem; a scan
with problems fails the stage (retrying would not change the files).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from station.scan.manifest import ManifestError, latest, sha256_bytes


def _check_image(folder_path: Path, rec: dict) -> str | None:
    f = folder_path / rec["image"]
    try:
        data = f.read_bytes()
    except FileNotFoundError:
        return "image file missing"
    except OSError as e:
        return f"cannot read image: {e.strerror}"
    if sha256_bytes(data) != rec["sha256"]:
        return "sha256 does not match the manifest"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return "image does not decode"
    if ("width" in rec and img.shape[1] != rec["width"]) or ("height" in rec and img.shape[0] != rec["height"]):
        return f"image is {img.shape[1]}x{img.shape[0]}, manifest says {rec.get('width')}x{rec.get('height')}"
    return None


def run(ctx) -> dict:
    from station.stages import StageFailed

    folder = ctx.folder
    doc = folder.status()
    problems: list[dict] = []
    messages: list[str] = []
    try:
        records = folder.manifest()
    except ManifestError as e:
        raise StageFailed(str(e), {"counts": {}, "problems": [{"problem": str(e)}]}) from None
    if doc["status"] == "scanning":
        problems.append({"problem": "scan is still being written (status 'scanning')"})
    newest = latest(records)
    ok = 0
    for (cam, view), rec in sorted(newest.items()):
        if cam not in doc["cameras"] or not 0 <= view < doc["views"]:
            problems.append({"camera": cam, "view": view, "image": rec["image"],
                             "problem": "not a camera/view of this scan"})
            continue
        why = _check_image(folder.path, rec)
        if why:
            problems.append({"camera": cam, "view": view, "image": rec["image"], "problem": why})
        else:
            ok += 1
    missing = [{"camera": c, "view": v} for v in range(doc["views"]) for c in doc["cameras"]
               if (c, v) not in newest]
    if missing and doc["status"] == "complete":
        problems += [{**m, "problem": "missing from a scan marked complete"} for m in missing]
    elif missing:
        messages.append(f"{len(missing)} view image(s) missing (scan status {doc['status']!r})")
    listed = {rec["image"] for rec in newest.values()}
    unlisted = sorted(p.relative_to(folder.path).as_posix() for p in folder.path.glob("images/*/*.png")
                      if p.relative_to(folder.path).as_posix() not in listed)
    if unlisted:
        messages.append(f"{len(unlisted)} image(s) on disk not in the manifest (run recovery): "
                        + ", ".join(unlisted[:5]))
    result = {
        "params": {"check_sha256": True, "check_decode": True},
        "scan_status": doc["status"],
        "counts": {"records": len(records), "views_listed": len(newest), "ok": ok,
                   "problems": len(problems), "missing": len(missing), "unlisted": len(unlisted),
                   "recaptured": len(records) - len(newest), "expected": doc["views"] * len(doc["cameras"])},
        "problems": problems, "missing": missing, "unlisted": unlisted, "messages": messages,
    }
    if problems:
        raise StageFailed(f"verify: {len(problems)} problem(s), first: {problems[0]['problem']}"
                          + (f" ({problems[0]['image']})" if "image" in problems[0] else ""), result)
    return result


def _stage():
    from station.stages import Stage

    return Stage("verify", run, "check every manifest image exists, decodes and matches its sha256")


STAGE = _stage()
