"""The station file's processing: section: URLs parsed and refused with FILE:LINE messages."""

import pytest

from farm_rig import ROOT
from station.config import ConfigError, load_station
from station.processing import SQLiteQueue, open_queue
from station.processing.urls import (parse_queue_url, parse_storage_url, queue_url_problem,
                                     storage_url_problem)


@pytest.mark.parametrize("url, problem", [
    ("sqlite://", None),
    ("celery+redis://farm:6379/0", None),
    ("celery+redis://10.0.0.5/2?visibility_timeout=7200&queue=nursery", None),
    ("sqlite:///var/x.db", "takes nothing after it"),
    ("redis://farm:6379/0", "scheme must be sqlite:// or celery+redis://"),
    ("celery+redis://:6379/0", "needs a host"),
    ("celery+redis://farm:99999/0", "port 1-65535"),
    ("celery+redis://farm/abc", "must be a number"),
    ("celery+redis://farm/0?visibility=3", "unknown option 'visibility'"),
    ("celery+redis://farm/0?visibility_timeout=-1", "must be positive"),
])
def test_queue_urls(url, problem):
    got = queue_url_problem(url)
    assert (got is None) if problem is None else (problem in got), got


@pytest.mark.parametrize("url, problem", [
    ("/mnt/farm/scans", None),
    ("s3://bucket/scans?endpoint=http://127.0.0.1:9000", None),
    ("mnt/farm", "an absolute path every machine mounts"),
    ("/mnt/../etc", "must not contain"),
    ("s3:///scans", "needs a bucket"),
    ("s3://b/x/../y", "must not contain"),
    ("s3://b/x?region=eu", "unknown option 'region'"),
    ("gs://b/x", "an absolute path every machine mounts, or s3://"),
])
def test_storage_urls(url, problem):
    got = storage_url_problem(url)
    assert (got is None) if problem is None else (problem in got), got


def test_parsed_urls():
    q = parse_queue_url("celery+redis://farm:6380/3?visibility_timeout=600")
    assert (q.backend, q.broker, q.visibility_timeout, q.queue_name) == ("celery", "redis://farm:6380/3", 600.0,
                                                                        "station")
    s = parse_storage_url("s3://bkt/a/b/?endpoint=http://h:9000")
    assert (s.kind, s.root, s.endpoint) == ("s3", "s3://bkt/a/b", "http://h:9000")
    assert parse_storage_url("/srv/farm/").root == "/srv/farm"


def _station_with(tmp_path, section: str):
    f = tmp_path / "station.yaml"
    f.write_text((ROOT / "profiles/station-sim.yaml").read_text() + section)
    return f


def test_station_file_processing_section(tmp_path):
    assert load_station(ROOT / "profiles/station-sim.yaml").processing.queue == "sqlite://"
    st = load_station(_station_with(tmp_path, "  processing:\n    queue: celery+redis://farm:6379/0\n"
                                              "    storage: /srv/farm\n"))
    assert st.processing.storage == "/srv/farm"
    assert isinstance(open_queue(load_station(ROOT / "profiles/station-sim.yaml").processing, tmp_path), SQLiteQueue)


def test_station_file_processing_errors_name_file_line_and_key(tmp_path):
    f = _station_with(tmp_path, "  processing:\n    queue: amqp://farm\n    storage: farm/scans\n    workers: 3\n")
    with pytest.raises(ConfigError) as e:
        load_station(f)
    text = str(e.value)
    n = len((ROOT / "profiles/station-sim.yaml").read_text().splitlines())
    assert f"{f}:{n + 2}: station.processing.queue: expected a processing queue URL (scheme must be" in text
    assert f"{f}:{n + 3}: station.processing.storage: expected a shared storage path or s3:// URL" in text
    assert f"{f}:{n + 4}: station.processing.workers: unknown key" in text
    f = _station_with(tmp_path, "  processing:\n    queue: celery+redis://farm:6379/0\n")
    with pytest.raises(ConfigError, match="processing.storage: required with a celery queue"):
        load_station(f)


def test_farm_commands_say_what_is_missing(tmp_path, capsys):
    from station.cli import main

    assert main(["handover", "--station", str(ROOT / "profiles/station-sim.yaml")]) == 2
    assert "processing.queue is sqlite://: the station's own `station worker` processes it" in capsys.readouterr().err
    assert main(["worker", "--backend", "celery", "--storage", "/srv/farm"]) == 2
    assert "needs --queue URL and --storage ROOT" in capsys.readouterr().err
    assert main(["worker", "--backend", "celery", "--queue", "celery+redis://b/0", "--storage", "srv"]) == 2
    assert "an absolute path every machine mounts" in capsys.readouterr().err
