"""Shared storage rules and the farm task body, without an engine."""

import json
import os

import pytest

from station.processing.storage import LocationRefused, check_location, fetch_stages, publish
from station.processing.task import run_task
from station.processing.urls import parse_storage_url


def test_locations_outside_the_roots_or_with_dotdot_are_refused(tmp_path):
    root = tmp_path / "shared"
    (root / "st-a" / "scan1").mkdir(parents=True)
    (tmp_path / "secret").mkdir()
    os.symlink(tmp_path / "secret", root / "escape")
    roots = [parse_storage_url(str(root)), parse_storage_url("s3://bkt/farm")]
    assert check_location(str(root / "st-a" / "scan1"), roots).kind == "path"
    assert check_location("s3://bkt/farm/st-a/scan1", roots).kind == "s3"
    for bad, why in [(f"{root}/st-a/../../secret", "'..' are not allowed"),
                     (f"{root}/st-a/./scan1", "'..' are not allowed"),
                     ("s3://bkt/farm/../other", "'..' are not allowed"),
                     (str(tmp_path / "secret"), "outside the storage roots"),
                     (str(root / "escape"), "outside the storage roots"),  # a symlink out of the root
                     (str(root), "outside the storage roots"),  # the root itself is no scan
                     ("s3://bkt/farmer/x", "outside the storage roots"),
                     ("s3://other/farm/x", "outside the storage roots"),
                     ("relative/scan", "outside the storage roots"),
                     ("", "non-empty string")]:
        with pytest.raises(LocationRefused, match=why):
            check_location(bad, roots)
    with pytest.raises(LocationRefused, match="no storage roots"):
        check_location(str(root / "st-a" / "scan1"), [])


def test_task_refuses_bad_locations_and_unknown_stages(tmp_path):
    roots = [str(tmp_path / "shared")]
    r = run_task(str(tmp_path / "elsewhere"), ["verify"], roots, "t1")
    assert r["status"] == "refused" and "outside the storage roots" in r["error"]
    r = run_task(str(tmp_path / "shared" / "x"), ["verify", "nosuch"], roots, "t2")
    assert r["status"] == "refused" and "unknown stage(s) nosuch" in r["error"]
    r = run_task(str(tmp_path / "shared" / "x"), "verify", roots, "t3")
    assert r["status"] == "refused" and "list of names" in r["error"]


def test_publish_copies_and_fetch_brings_stages_back(tmp_path, noise_scan):
    data, shared = tmp_path / "data", tmp_path / "shared"
    shared.mkdir()
    scan = noise_scan(data, "P1")
    root = parse_storage_url(str(shared))
    loc = publish(scan.path, root, "st-a")
    assert loc == str((shared / "st-a" / scan.path.name).resolve())
    assert publish(scan.path, root, "st-a") == loc  # again: the same place, replaced whole
    r = run_task(loc, ["verify"], [root], "task-1", delivery=1)
    assert r["status"] == "done" and not (scan.path / "stages").exists()
    assert fetch_stages(loc, root, scan.path) == ["verify.json"]
    rec = json.loads((scan.path / "stages/verify.json").read_text())
    assert rec["attempt"]["task"] == "task-1" and rec["attempt"]["earlier"] == []
    # a duplicate delivery of the same task skips the finished stage; a new task runs it
    # again and its JSON keeps the earlier attempt
    again = run_task(loc, ["verify"], [root], "task-1", delivery=2)
    assert again["skipped"] == ["verify"]
    run_task(loc, ["verify"], [root], "task-2")
    rec2 = json.loads((shared / "st-a" / scan.path.name / "stages/verify.json").read_text())
    assert rec2["attempt"]["task"] == "task-2" and [e["task"] for e in rec2["attempt"]["earlier"]] == ["task-1"]
    # a scan already under the root is processed where it is
    inside = noise_scan(shared / "st-b", "P2")
    assert publish(inside.path, root, "st-b") == str(inside.path.resolve())
