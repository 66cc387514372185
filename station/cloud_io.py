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


_PLY_READ_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
                   "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4",
                   "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


class PlyFormatError(ValueError):
    """A PLY file that cannot be read; the message names the file, the header line or the
    vertex, and what is wrong."""


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY by name ('x', 'y', ..., in file order), native byte order.

    The one PLY reader of the station: the stages read the reconstruction's clouds with
    it, `station analyze` reads other scanners' clouds (CloudCompare, open3d, meshes
    with faces), the simulator reads its labelled clouds. Formats ascii, binary little
    and big endian; the vertex element is read, elements after it (faces) are skipped,
    fixed-size elements before it are stepped over. Errors are `PlyFormatError`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PlyFormatError(f"{path}: cannot read: {e}") from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PlyFormatError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    nl = data.find(b"\n", end)
    body = len(data) if nl < 0 else nl + 1
    fmt, elements = None, []  # [name, count, [(property, dtype or None for a list)]]
    for no, line in enumerate(data[:end].decode("ascii", errors="replace").splitlines()[1:], start=2):
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) == 3:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3 and w[2].isdigit():
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) >= 3 and w[1] == "list":
            elements[-1][2].append((w[-1], None))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in _PLY_READ_TYPES:
            elements[-1][2].append((w[2], _PLY_READ_TYPES[w[1]]))
        else:
            raise PlyFormatError(f"{path}: header line {no}: cannot parse {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PlyFormatError(f"{path}: need format ascii, binary_little_endian or binary_big_endian, "
                             f"found {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise PlyFormatError(f"{path}: no vertex element")
    before = elements[:names.index("vertex")]
    _, count, props = elements[names.index("vertex")]
    if any(t is None for _, t in props):
        raise PlyFormatError(f"{path}: list properties in the vertex element are not supported")
    if any(t is None for e in before for _, t in e[2]):
        raise PlyFormatError(f"{path}: list elements before the vertex element are not supported")
    if fmt == "ascii":
        skip = sum(e[1] for e in before)
        rows = [r for r in data[body:].decode("ascii", errors="replace").split("\n") if r.strip()]
        rows = rows[skip:skip + count]
        if len(rows) < count:
            raise PlyFormatError(f"{path}: truncated: {count} vertices declared, {len(rows)} lines found")
        try:
            arr = np.array([r.split()[:len(props)] for r in rows], dtype=np.float64).reshape(count, len(props))
        except ValueError:
            _raise_bad_ascii_vertex(path, rows, len(props))
        return {n: arr[:, j].astype(t) for j, (n, t) in enumerate(props)}
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body + sum(e[1] * np.dtype([(n, order + t) for n, t in e[2]]).itemsize for e in before)
    dt = np.dtype([(n, order + t) for n, t in props])
    if len(data) - offset < count * dt.itemsize:
        raise PlyFormatError(f"{path}: truncated: {count} vertices need {count * dt.itemsize} bytes after "
                             f"byte {offset}, found {max(0, len(data) - offset)}")
    rec = np.frombuffer(data, dtype=dt, count=count, offset=offset)
    return {n: rec[n].astype(rec[n].dtype.newbyteorder("=")) for n, _ in props}


def _raise_bad_ascii_vertex(path: Path, rows: list[str], n_props: int) -> None:
    """Name the first ascii vertex row that does not hold `n_props` numbers."""
    for i, r in enumerate(rows):
        vals = r.split()
        if len(vals) < n_props:
            raise PlyFormatError(f"{path}: vertex {i}: expected {n_props} values, got {len(vals)}")
        for v in vals[:n_props]:
            try:
                float(v)
            except ValueError:
                raise PlyFormatError(f"{path}: vertex {i}: bad value {v!r} in {r!r}") from None
    raise PlyFormatError(f"{path}: the vertex rows do not parse")
