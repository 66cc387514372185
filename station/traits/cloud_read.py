"""Reading clouds from other scanners: PLY, PCD, XYZ / TXT, with every per-point field.

Why our own reader: open3d reads PLY and PCD but keeps only points, colours and normals,
so a per-point label (a PLY property, a PCD field, a text column) would be lost. PLY
goes through the station's one PLY reader (`station.cloud_io.read_ply`: ascii, binary
little or big endian, faces skipped); PCD (ascii and binary; binary_compressed through
open3d, without extra fields) and whitespace- or comma-separated text (x y z first,
then named or numbered columns) are read here. Errors name the file and what is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


class CloudReadError(ValueError):
    """The cloud file cannot be read; the message names the file and the problem."""


@dataclass
class Cloud:
    points: np.ndarray  # (N,3) float64, in the file's units until scaled
    colors: np.ndarray | None  # (N,3) uint8
    fields: dict[str, np.ndarray]  # every other per-point field by name


def read_cloud(path: str | Path) -> Cloud:
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".ply":
        return _read_ply(path)
    if ext == ".pcd":
        return _read_pcd(path)
    if ext in (".xyz", ".txt", ".csv", ".pts", ".asc"):
        return _read_text(path)
    raise CloudReadError(f"{path}: unknown cloud format {ext!r} (expected .ply, .pcd, .xyz or .txt)")


def _colors(rec_get, names) -> np.ndarray | None:
    for trio in (("red", "green", "blue"), ("r", "g", "b")):
        if set(trio) <= set(names):
            c = np.stack([np.asarray(rec_get(n), dtype=np.float64) for n in trio], 1)
            if c.size and c.max() <= 1.0:
                c = c * 255.0
            return np.clip(np.round(c), 0, 255).astype(np.uint8)
    return None


def _split(path, names, get) -> Cloud:
    for a in "xyz":
        if a not in names:
            raise CloudReadError(f"{path}: no {a!r} field (fields: {', '.join(names)})")
    pts = np.stack([np.asarray(get(a), dtype=np.float64) for a in "xyz"], 1)
    colors = _colors(get, names)
    skip = {"x", "y", "z", "red", "green", "blue", "r", "g", "b", "alpha"}
    fields = {n: np.asarray(get(n)) for n in names if n not in skip}
    return Cloud(pts, colors, fields)


def _read_ply(path: Path) -> Cloud:
    from station.cloud_io import PlyFormatError, read_ply

    try:
        cols = read_ply(path)
    except PlyFormatError as e:
        raise CloudReadError(str(e)) from None
    return _split(path, list(cols), cols.__getitem__)


def _read_pcd(path: Path) -> Cloud:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CloudReadError(f"{path}: cannot read: {e}") from None
    head, pos = {}, 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise CloudReadError(f"{path}: PCD header has no DATA line")
        line = data[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        head[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        names = head["FIELDS"]
        sizes = [int(v) for v in head["SIZE"]]
        types = head["TYPE"]
        counts = [int(v) for v in head.get("COUNT", ["1"] * len(names))]
        n = int(head["POINTS"][0]) if "POINTS" in head else int(head["WIDTH"][0]) * int(head["HEIGHT"][0])
    except (KeyError, ValueError, IndexError) as e:
        raise CloudReadError(f"{path}: PCD header lacks or garbles {e}") from None
    mode = head["DATA"][0].lower()
    kinds = {"F": "f", "I": "i", "U": "u"}
    cols = []
    for nm, sz, tp, ct in zip(names, sizes, types, counts):
        for k in range(ct):
            cols.append((nm if ct == 1 else f"{nm}_{k}", f"<{kinds[tp]}{sz}"))
    if mode == "ascii":
        rows = [r.split() for r in data[pos:].decode("ascii", errors="replace").splitlines() if r.strip()][:n]
        arr = np.array(rows, dtype=np.float64)
        got = {nm: arr[:, i] for i, (nm, _) in enumerate(cols)}
    elif mode == "binary":
        dt = np.dtype(cols)
        if len(data) - pos < n * dt.itemsize:
            raise CloudReadError(f"{path}: truncated: {n} points need {n * dt.itemsize} bytes")
        rec = np.frombuffer(data, dtype=dt, count=n, offset=pos)
        got = {nm: rec[nm] for nm in dt.names}
    else:  # binary_compressed: open3d decodes it, extra fields are lost
        import open3d as o3d

        pc = o3d.io.read_point_cloud(str(path))
        pts = np.asarray(pc.points, dtype=np.float64)
        colors = (np.asarray(pc.colors) * 255).round().astype(np.uint8) if pc.has_colors() else None
        return Cloud(pts, colors, {})
    if "rgb" in got and "red" not in got:  # PCL packs colour into one float
        packed = np.asarray(got.pop("rgb"), dtype=np.float32).view(np.uint32)
        got["red"], got["green"], got["blue"] = (packed >> 16) & 255, (packed >> 8) & 255, packed & 255
    return _split(path, list(got), got.__getitem__)


def _read_text(path: Path) -> Cloud:
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise CloudReadError(f"{path}: cannot read: {e}") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith(("#", "//"))]
    if not lines:
        raise CloudReadError(f"{path}: no points")
    first = lines[0].replace(",", " ").split()
    try:
        [float(v) for v in first]
        header = None
    except ValueError:
        header = [h.lower() for h in first]
        lines = lines[1:]
    try:
        arr = np.array([ln.replace(",", " ").split() for ln in lines], dtype=np.float64)
    except ValueError as e:
        raise CloudReadError(f"{path}: rows are not all numbers of the same count: {e}") from None
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise CloudReadError(f"{path}: need at least 3 columns (x y z), got {arr.shape}")
    names = header if header and len(header) == arr.shape[1] else ["x", "y", "z"] + [
        f"col{i}" for i in range(3, arr.shape[1])]
    cols = {nm: arr[:, i] for i, nm in enumerate(names)}
    return _split(path, names, cols.__getitem__)
