"""Crash-safe writes: whole files or nothing, versioned files never replaced, torn journals."""

import pytest

from station.atomic import append_jsonl, read_jsonl, write_bytes_atomic, write_bytes_new, write_json_atomic


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "sub" / "a.json"
    write_json_atomic(p, {"x": 1})
    write_json_atomic(p, {"x": 2})
    assert p.read_text().strip().endswith("}") and '"x": 2' in p.read_text()
    assert [q.name for q in p.parent.iterdir()] == ["a.json"]


def test_new_file_is_never_replaced(tmp_path):
    p = tmp_path / "cal.json"
    write_bytes_new(p, b"first")
    with pytest.raises(FileExistsError):
        write_bytes_new(p, b"second")
    assert p.read_bytes() == b"first"
    assert [q.name for q in tmp_path.iterdir()] == ["cal.json"]


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "a.bin"
    write_bytes_atomic(p, b"old")
    with pytest.raises(TypeError):
        write_bytes_atomic(p, "not bytes")  # fails mid-write
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["a.bin"]


def test_journal_ignores_a_torn_last_line_but_not_a_torn_middle(tmp_path):
    j = tmp_path / "m.jsonl"
    append_jsonl(j, {"view": 0})
    append_jsonl(j, {"view": 1})
    with open(j, "a") as f:
        f.write('{"view": 2, "ima')  # power lost mid-append
    assert read_jsonl(j) == [{"view": 0}, {"view": 1}]
    j.write_text('{"view": 0}\n{"vi\n{"view": 2}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_jsonl(j)
