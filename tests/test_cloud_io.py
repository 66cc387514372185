"""station.cloud_io: the one PLY reader and writer every stage and `station analyze` use."""

import numpy as np
import pytest

from station.cloud_io import PlyFormatError, read_ply, write_ply


def test_round_trip_keeps_points_colours_and_extra_fields(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    rgb = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    lab = rng.integers(0, 3, size=50).astype(np.uint8)
    write_ply(tmp_path / "c.ply", pts, rgb, fields={"label": lab})
    r = read_ply(tmp_path / "c.ply")
    np.testing.assert_allclose(np.c_[r["x"], r["y"], r["z"]], pts, atol=1e-6)
    np.testing.assert_array_equal(np.c_[r["red"], r["green"], r["blue"]], rgb)
    np.testing.assert_array_equal(r["label"], lab)


def test_big_endian_with_a_header_element_before_and_faces_after(tmp_path):
    """Meshes from other tools: a fixed-size element before the vertices is stepped over,
    the faces (a list property) after them are skipped."""
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    head = (b"ply\nformat binary_big_endian 1.0\ncomment from elsewhere\nelement camera 1\n"
            b"property double focal\nelement vertex 4\nproperty float x\nproperty float y\n"
            b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    body = np.array([35.0], ">f8").tobytes() + pts.astype(">f4").tobytes()
    body += b"\x03" + np.array([0, 1, 2], ">i4").tobytes()
    (tmp_path / "m.ply").write_bytes(head + body)
    r = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(np.c_[r["x"], r["y"], r["z"]], pts)
    assert r["x"].dtype.byteorder in ("=", "<")


@pytest.mark.parametrize("data, what", [
    (b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
     b"element vertex 1\nproperty float x\nend_header\n", "list elements before"),
    (b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\x00\x00",
     "truncated: 3 vertices need 12 bytes"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n1 2\n3\n",
     "vertex 1: expected 2 values"),
    (b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n", "binary_middle_endian"),
    (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no vertex element"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n1 2 banana\n", "vertex 0: bad value 'banana'"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quux x\nend_header\n", "header line 4"),
    (b"\x00\x01garbage", "not a PLY"),
])
def test_bad_files_name_the_file_and_the_fault(tmp_path, data, what):
    p = tmp_path / "bad.ply"
    p.write_bytes(data)
    with pytest.raises(PlyFormatError) as e:
        read_ply(p)
    assert str(p) in str(e.value) and what in str(e.value)
