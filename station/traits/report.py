"""The traits reports: the record of stages/traits.json, skeleton PLYs, the PNG sheet and
the results CSV row (docs/traits.md). Every file is written atomically."""

from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

import numpy as np

from station.atomic import write_bytes_atomic
from station.traits.measure import EXTRA_KEYS, TRAIT_KEYS, Measured
from station.traits.skeleton import polyline_ply_bytes

CSV_COLUMNS = ("scan_id", "plant_id", "species", "profile", "measured_at", "grade", "graded", "reason",
               *TRAIT_KEYS, *EXTRA_KEYS, "leaves", "messages", "scan_path")
LABEL_RGB = {0: (40, 90, 220), 1: (40, 170, 60), 2: (220, 50, 40)}  # the seed's Fig. 7: pot blue, stem green, leaf red


def label_colours(labels: np.ndarray) -> np.ndarray:
    lab = np.minimum(np.asarray(labels).astype(np.int64), 2)
    lut = np.array([LABEL_RGB[0], LABEL_RGB[1], LABEL_RGB[2]], dtype=np.uint8)
    return lut[np.clip(lab, 0, 2)]


def write_skeletons(out: Path, m: Measured) -> list[str]:
    if m.skeleton is None:
        return []
    write_bytes_atomic(out / "skeleton_raw.ply", polyline_ply_bytes(
        m.skeleton.raw, "station traits: raw stem skeleton (contraction, main path, NN sort), mm"))
    write_bytes_atomic(out / "skeleton_refined.ply", polyline_ply_bytes(
        m.skeleton.refined, "station traits: refined stem skeleton (multi-iteration plane method), mm"))
    return ["skeleton_raw.ply", "skeleton_refined.ply"]


def _fmt(v, unit="", nd=1) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}{unit}"


def sheet_png(points: np.ndarray, labels: np.ndarray, m: Measured, grade: dict, title: str,
              max_points: int = 30000) -> bytes:
    """A one-page sheet: the segmented cloud from the front (x-y) and the side (z-y) with the
    skeletons, the height and the diameter slice drawn in; the numbers and the grade."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    P = np.asarray(points)
    lab = np.asarray(labels)
    if len(P) > max_points:
        pick = np.random.default_rng(0).choice(len(P), max_points, replace=False)
        P, lab = P[pick], lab[pick]
    col = label_colours(lab) / 255.0
    fig = Figure(figsize=(13, 7.5), dpi=100)
    axes = [fig.add_axes([0.03, 0.06, 0.30, 0.86]), fig.add_axes([0.35, 0.06, 0.30, 0.86])]
    for ax, (h, name) in zip(axes, ((0, "front (x-y)"), (2, "side (z-y)"))):
        ax.scatter(P[:, h], P[:, 1], s=0.4, c=col, linewidths=0)
        sk = m.skeleton
        if sk is not None:
            ax.plot(sk.raw[:, h], sk.raw[:, 1], "o--", color="orange", ms=3, lw=1, label="raw skeleton")
            ax.plot(sk.refined[:, h], sk.refined[:, 1], "-", color="black", lw=1.2, label="refined skeleton")
        if m.diameter_slice is not None and len(m.diameter_slice):
            d = m.diameter_slice
            ax.scatter(d[:, h], d[:, 1], s=3, c="magenta", label="ground-diameter slice")
            g = m.geometry.get("slice")
            if g:
                for off in (0.0, g["thickness_mm"]):
                    y = g["base"][1] + off * g["normal"][1]
                    ax.axhline(y, color="magenta", lw=0.6, ls=":")
        hy = m.geometry.get("height_y")
        if hy:
            x0 = float(np.percentile(P[:, h], 99)) if len(P) else 0.0
            for y in hy:
                ax.axhline(y, color="grey", lw=0.6)
            ax.annotate("", xy=(x0, hy[1]), xytext=(x0, hy[0]), arrowprops=dict(arrowstyle="<->", color="grey"))
            ax.text(x0, (hy[0] + hy[1]) / 2, f" H {hy[1] - hy[0]:.1f} mm", color="dimgrey", va="center")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("mm")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(loc="upper left", fontsize=7, markerscale=3)
    v = m.values
    lines = [title, "", grade["text"], "",
             f"plant height H     {_fmt(v.get('plant_height_mm'), ' mm')}",
             f"ground diameter W  {_fmt(v.get('ground_diameter_mm'), ' mm', 2)}  (circle fit)",
             f"   seed's formula  {_fmt(v.get('ground_diameter_seed_mm'), ' mm', 2)}",
             f"stem length L      {_fmt(v.get('stem_length_mm'), ' mm')}  (refined)",
             f"   raw skeleton    {_fmt(v.get('stem_length_raw_mm'), ' mm')}",
             f"ratio H/W          {_fmt(v.get('height_diameter_ratio'), '', 1)}",
             f"crown width        {_fmt(v.get('crown_width_mm'), ' mm')}",
             f"crown height       {_fmt(v.get('crown_height_mm'), ' mm')}"]
    if "leaf_area_mm2" in v:
        lines.append(f"leaf area          {_fmt(v.get('leaf_area_mm2') / 100.0 if v.get('leaf_area_mm2') else None, ' cm²')}"
                     f"  ({len(m.leaves or [])} leaves)")
    if m.messages:
        lines += ["", "messages:"] + [f"- {t[:70]}" for t in m.messages[:6]]
    fig.text(0.67, 0.92, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=9.5)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def csv_row(meta: dict, record: dict, grade: dict) -> dict:
    row = {k: "" for k in CSV_COLUMNS}
    row.update({k: meta.get(k, "") for k in ("scan_id", "plant_id", "species", "profile", "scan_path")})
    row["measured_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    row["grade"] = grade.get("grade") or ""
    row["graded"] = "yes" if grade.get("graded") else "no"
    row["reason"] = grade.get("reason") or ""
    for k in (*TRAIT_KEYS, *EXTRA_KEYS):
        val = record.get(k)
        row[k] = "" if val is None else f"{val:.4f}"
    row["leaves"] = "" if record.get("leaves") is None else str(len(record["leaves"]))
    row["messages"] = " | ".join(record.get("messages", []))
    return row


def append_results_csv(path: Path, row: dict) -> None:
    """Add the scan's row to the results table (a rerun of the same scan replaces its row);
    rewritten atomically so a reader never sees half a row."""
    rows: list[dict] = []
    if path.exists():
        with path.open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if not (row["scan_id"] and r.get("scan_id") == row["scan_id"])]
    rows.append(row)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in CSV_COLUMNS})
    write_bytes_atomic(path, buf.getvalue().encode())
