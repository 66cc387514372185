"""Point clouds on disk: binary little-endian PLY, the open format CloudCompare and open3d read.

Why our own writer: the station writes every file through station.atomic (temporary
name, fsync, rename), so a cloud is built as bytes and handed over whole; and later
stages add per-point fields (labels, segment ids) that open3d's writer drops. Each
vertex holds x, y, z (float32, mm), then optionally nx, ny, nz (float32), red, green,
blue (uchar) and any named scalar fields (docs/reconstruction.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from station.atomic import write_bytes_atomic

_PLY_TYPES = {np.dtype("float32"): "float", np.dtype("float64"): "double", np.dtype("uint8"): "uchar",
              np.dtype("int32"): "int", np.dtype("uint16"): "ushort", np.dtype("int16"): "short",
              np.dtype("uint32"): "uint"}


def ply_bytes(points: np.ndarray, colors: np.ndarray | None = None, normals: np.ndarray | None = None,
              fields: dict[str, np.ndarray] | None = None, comments: list[str] | None = None) -> bytes:
    """A binary PLY of the cloud (see the module docstring for the vertex layout)."""
    P = np.asarray(points)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points: expected an (N,3) array, got {P.shape}")
    n = len(P)
    cols: list[tuple[str, np.ndarray]] = [(a, P[:, i].astype("<f4")) for i, a in enumerate("xyz")]
    if normals is not None:
        N = np.asarray(normals)
        if N.shape != (n, 3):
            raise ValueError(f"normals: expected ({n},3), got {N.shape}")
        cols += [(a, N[:, i].astype("<f4")) for i, a in enumerate(("nx", "ny", "nz"))]
    if colors is not None:
        C = np.asarray(colors)
        if C.shape != (n, 3):
            raise ValueError(f"colors: expected ({n},3), got {C.shape}")
        cols += [(a, C[:, i].astype("u1")) for i, a in enumerate(("red", "green", "blue"))]
    for name, arr in (fields or {}).items():
        a = np.asarray(arr)
        if a.shape != (n,):
            raise ValueError(f"field {name}: expected ({n},), got {a.shape}")
        if a.dtype not in _PLY_TYPES:
            a = a.astype("<f4")
        cols.append((name, a.astype(a.dtype.newbyteorder("<"))))
    rec = np.empty(n, dtype=[(name, a.dtype) for name, a in cols])
    for name, a in cols:
        rec[name] = a
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in (comments or [])]
    header.append(f"element vertex {n}")
    header += [f"property {_PLY_TYPES[np.dtype(a.dtype.str.lstrip('<|'))]} {name}" for name, a in cols]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + rec.tobytes()


def write_ply(path: str | Path, points, colors=None, normals=None, fields=None, comments=None) -> None:
    """Write the cloud atomically (a reader sees the old file or the whole new one)."""
    write_bytes_atomic(path, ply_bytes(points, colors, normals, fields, comments))


_PLY_READ_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
                   "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4",
                   "uint32": "<u4", "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY (binary little-endian or ascii) by name: 'x', 'y', ...

    Why here: the stages after reconstruction read its clouds, and clouds from other
    scanners (CloudCompare, open3d); elements after the vertices (faces) are ignored.
    Errors are ValueError naming the file."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    body = data.index(b"\n", end) + 1
    fmt, count, props, element = None, None, [], None
    for no, line in enumerate(data[:end].decode("ascii", errors="replace").splitlines()[1:], start=2):
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) == 3:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3:
            element = w[1]
            if element == "vertex":
                count = int(w[2])
            elif count is None:
                raise ValueError(f"{path}: header line {no}: element {element!r} before the vertices")
        elif w[0] == "property" and element == "vertex":
            if len(w) != 3 or w[1] not in _PLY_READ_TYPES:
                raise ValueError(f"{path}: header line {no}: unsupported vertex property {line!r}")
            props.append((w[2], _PLY_READ_TYPES[w[1]]))
    if fmt not in ("binary_little_endian", "ascii") or count is None:
        raise ValueError(f"{path}: need format binary_little_endian or ascii and a vertex element")
    dtype = np.dtype(props)
    if fmt == "binary_little_endian":
        if len(data) - body < count * dtype.itemsize:
            raise ValueError(f"{path}: truncated: {count} vertices need {count * dtype.itemsize} bytes, "
                             f"found {len(data) - body}")
        rec = np.frombuffer(data, dtype=dtype, count=count, offset=body)
    else:
        vals = np.array(data[body:].split()[:count * len(props)], dtype=np.float64)
        if len(vals) < count * len(props):
            raise ValueError(f"{path}: truncated: {count} vertices declared, fewer values found")
        vals = vals.reshape(count, len(props))
        rec = np.empty(count, dtype=dtype)
        for j, (name, _) in enumerate(props):
            rec[name] = vals[:, j]
    return {name: np.array(rec[name]) for name, _ in props}
