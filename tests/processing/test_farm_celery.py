"""The farm on the real engine: redis-server started here, Celery workers in
subprocesses (`station worker --backend celery`), the station's hand-over in a thread.
Two stations, one with its scans on a shared path, one on an S3 server (moto); a worker SIGKILLed mid-stage; the
broker SIGKILLed for 10 s while the daemon goes on scanning."""

from __future__ import annotations

import json
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

pytest.importorskip("celery", reason="celery is not installed (pip install -e '.[farm,dev]')")

from farm_rig import ROOT, FarmWorker, farm_picture, wait_for  # noqa: E402

from station.processing.celery_backend import make_app, send, task_state  # noqa: E402
from station.processing.handover import Handover  # noqa: E402
from station.processing.urls import parse_queue_url, parse_storage_url  # noqa: E402
from station.queue import JobQueue  # noqa: E402
from station.registry import Registry  # noqa: E402


def queue_url(redis, **opts) -> str:
    q = "&".join(f"{k}={v}" for k, v in {"visibility_timeout": 3, "restore_interval": 0.5, **opts}.items())
    return f"celery+redis://127.0.0.1:{redis.port}/0?{q}"


@contextmanager
def handover(data_dir, qurl, storage, station="st-a", **kw):
    h = Handover(data_dir, parse_queue_url(qurl), parse_storage_url(storage), station, lease_s=30, **kw)
    stop = threading.Event()
    errors = []

    def run():
        try:
            h.run(stop, poll_s=0.1)
        except BaseException as e:  # noqa: BLE001 - reported by the test
            errors.append(e)
    t = threading.Thread(target=run, name="handover", daemon=True)
    t.start()
    try:
        yield h
    finally:
        stop.set()
        t.join(30)
    assert not errors, f"the hand-over died: {errors[0]!r}"


def jobs_done(data_dir, n):
    jobs = JobQueue(data_dir).jobs()
    failed = [j for j in jobs if j["status"] == "failed"]
    assert not failed, f"failed: {[(j['scan_id'], j['last_error']) for j in failed]}"
    return len(jobs) == n and all(j["status"] == "done" for j in jobs)


def stage_record(scan: Path, stage: str) -> dict:
    return json.loads((scan / "stages" / f"{stage}.json").read_text())


def test_two_stations_one_farm_path_and_s3_refusals_and_status(tmp_path, redis_server, noise_scan, s3_server,
                                                               capsys):
    """Station st-a keeps its scans on a shared path, st-b on an S3 store; one worker
    serves both; a task outside the storage roots or with '..' is refused."""
    import fsspec

    fs = fsspec.filesystem("s3", client_kwargs={"endpoint_url": s3_server}, skip_instance_cache=True)
    fs.mkdir("farm-bucket")
    shared, s3 = tmp_path / "shared", f"s3://farm-bucket/scans?endpoint={s3_server}"
    shared.mkdir()
    data_a, data_b = tmp_path / "station-a", tmp_path / "station-b"
    qurl = queue_url(redis_server)
    app = make_app(qurl)
    w = FarmWorker("w1@farm", qurl, [str(shared), s3], tmp_path, stages="farm_stages:QUICK")
    scans = [noise_scan(data_a, f"F{i}") for i in range(2)]
    for sc in scans:
        JobQueue(data_a).enqueue(sc.path, ["verify", "contact_sheet"])
    scan_b = noise_scan(data_b, "S1")
    JobQueue(data_b).enqueue(scan_b.path, ["verify", "contact_sheet"])
    w.wait_ready(app)
    try:
        with handover(data_a, qurl, str(shared)) as ha, handover(data_b, qurl, s3, station="st-b") as hb:
            wait_for(lambda: jobs_done(data_a, 2) and jobs_done(data_b, 1), 60, "every job done on the farm",
                     explain=lambda: farm_picture([data_a, data_b], None, app, [w]))
            bad = {"outside": str(data_a / "scans" / scans[0].path.name),
                   "dotdot": f"{shared}/st-a/../../station-a/scans/{scans[0].path.name}",
                   "s3-outside": "s3://farm-bucket/elsewhere/x"}
            for tid, loc in bad.items():
                send(app, tid, loc, ["verify"])
            results = {tid: wait_for(lambda t=tid: task_state(app, t)[1], 30, f"task {tid}") for tid in bad}
        assert ha.stats["done"] == 2 and hb.stats["done"] == 1
    finally:
        w.stop()
    for tid, res in results.items():
        assert res["status"] == "refused", (tid, res)
    assert "outside the storage roots" in results["outside"]["error"]
    assert "outside the storage roots" in results["s3-outside"]["error"]
    assert "'..' are not allowed" in results["dotdot"]["error"]
    reg = {sc["scan_id"]: sc for sc in Registry(data_a).scans()}
    for sc in scans:
        # the station's own folder got stages/ back; the registry learnt the result
        rec = stage_record(sc.path, "verify")
        assert rec["status"] == "ok" and rec["attempt"]["task"].startswith(f"st-a/{sc.path.name}/job")
        assert rec["attempt"]["delivery"] == 1 and rec["attempt"]["earlier"] == []
        assert rec["attempt"]["worker"].startswith("w1@farm:") and (sc.path / "stages/contact_sheet.png").exists()
        assert (shared / "st-a" / sc.path.name / "stages/verify.json").exists()  # the published copy
        assert reg[sc.path.name]["job_status"] == "done"
        job = [j for j in JobQueue(data_a).jobs() if j["scan_id"] == sc.path.name][0]
        assert job["finished_stages"] == ["verify", "contact_sheet"] and job["attempts"] == 1
        assert job["timings"]["verify"]["task"] == rec["attempt"]["task"]
    # st-b: the scan went up to S3, the stages came back exactly as the worker put them
    key = f"farm-bucket/scans/st-b/{scan_b.path.name}"
    assert fs.exists(f"{key}/scan.json") and fs.exists(f"{key}/stages/contact_sheet.png")
    rec = stage_record(scan_b.path, "contact_sheet")
    assert rec["status"] == "ok" and rec["attempt"]["task"].startswith("st-b/")
    assert json.loads(fs.cat_file(f"{key}/stages/contact_sheet.json")) == rec
    assert Registry(data_b).scans()[0]["job_status"] == "done"
    # station status --queue shows the jobs and the farm's broker from the station file
    st = tmp_path / "station.yaml"
    st.write_text((ROOT / "profiles/station-sim.yaml").read_text()
                  + f"  processing:\n    queue: {qurl}\n    storage: {shared}\n")
    from station.cli import main

    capsys.readouterr()
    assert main(["status", "--queue", "--station", str(st), "--data-dir", str(data_a),
                 "--socket", str(tmp_path / "none.sock"), "--json"]) == 3  # no daemon here, said so
    out = json.loads(capsys.readouterr().out)["queue"]
    assert out["backend"]["backend"] == "celery" and out["backend"]["reachable"] is True
    assert out["counts"]["done"] == 2 and [j["status"] for j in out["jobs"]] == ["done", "done"]


def test_worker_killed_mid_stage_is_retried_from_its_last_finished_stage(tmp_path, redis_server, noise_scan):
    shared = tmp_path / "shared"
    data = shared / "st-a"  # the station's data dir is on the shared mount: processed in place
    qurl = queue_url(redis_server)
    app = make_app(qurl)
    scan = noise_scan(data, "K1")
    JobQueue(data).enqueue(scan.path, ["verify", "hold", "contact_sheet"])
    doomed = FarmWorker("doomed@farm", qurl, [str(shared)], tmp_path, stages="farm_stages:HOLD",
                        env={"FARM_HOLD_S": "120"}).wait_ready(app)
    rescuer = None
    try:
        with handover(data, qurl, str(shared)) as h:
            wait_for(lambda: list((scan.path / "stages").glob(f"hold-started-{doomed.proc.pid}")), 60,
                     "the doomed worker inside the hold stage")
            verify_before = (scan.path / "stages/verify.json").read_text()
            doomed.kill()
            rescuer = FarmWorker("rescuer@farm", qurl, [str(shared)], tmp_path, stages="farm_stages:HOLD",
                                 env={"FARM_HOLD_S": "0"}).wait_ready(app)
            wait_for(lambda: jobs_done(data, 1), 60, "the job done by the rescuer",
                     explain=lambda: farm_picture([data], h, app, [doomed, rescuer]))
        assert h.stats == {**h.stats, "done": 1, "sent": 1, "failed": 0}  # handed over once, done once
    finally:
        doomed.stop()
        if rescuer:
            rescuer.stop()
    assert (scan.path / "stages/verify.json").read_text() == verify_before  # verify was not run again
    v, hold, sheet = (stage_record(scan.path, s)["attempt"] for s in ("verify", "hold", "contact_sheet"))
    assert v["delivery"] == 1 and v["worker"].startswith("doomed@farm")
    assert hold["delivery"] == 2 and sheet["delivery"] == 2 and hold["worker"].startswith("rescuer@farm")
    assert v["task"] == hold["task"] == sheet["task"]  # one task, delivered twice
    assert hold["earlier"] == [] and sheet["earlier"] == []  # each stage's JSON written once
    job = JobQueue(data).job(1)
    assert job["attempts"] == 1 and job["finished_stages"] == ["verify", "hold", "contact_sheet"]


def test_a_task_the_broker_lost_is_handed_over_again(tmp_path, redis_server, noise_scan):
    """A message gone from Redis (a broker restarted without its append-only file, a
    worker killed between taking a message and recording it) leaves a task that never
    ends: the hand-over finds it in neither the queue nor the delivered set, fails the
    job with a retry and sends it again; a worker started afterwards finishes it."""
    import redis

    shared = tmp_path / "shared"
    data = shared / "st-a"
    qurl = queue_url(redis_server)
    app = make_app(qurl)
    scan = noise_scan(data, "L1")
    JobQueue(data).enqueue(scan.path, ["verify", "contact_sheet"])
    worker = None
    with handover(data, qurl, str(shared), lost_check_s=0.5, retry_delay_s=0.2) as h:
        wait_for(lambda: h.stats["sent"] == 1, 30, "the first hand-over")
        first = next(iter(h.in_flight.values())).task_id
        assert app.AsyncResult(first).state == "PENDING"
        # no worker: the message waits in the broker, and a message that waits is not lost
        wait_for(lambda: h.stats["broker_checks"] >= 3, 30, "three looks into the broker")
        assert h.stats["lost"] == 0 and h.stats["sent"] == 1
        redis.Redis(port=redis_server.port).delete(app.conf.station_queue.queue_name)  # the broker loses it
        wait_for(lambda: h.stats["lost"] == 1 and h.stats["sent"] == 2, 30, "the lost task sent again",
                 explain=lambda: farm_picture([data], h, app))
        job = JobQueue(data).jobs()[0]
        assert job["attempts"] == 2 and "farm lost task" in job["last_error"] and first in job["last_error"]
        worker = FarmWorker("w1@farm", qurl, [str(shared)], tmp_path, stages="farm_stages:QUICK").wait_ready(app)
        try:
            wait_for(lambda: jobs_done(data, 1), 60, "the job done on its second attempt",
                     explain=lambda: farm_picture([data], h, app, [worker]))
        finally:
            worker.stop()
    rec = stage_record(scan.path, "verify")
    assert rec["status"] == "ok" and rec["attempt"]["task"] != first and "attempt2" in rec["attempt"]["task"]
    assert h.stats["lost"] == 1 and h.stats["done"] == 1


def _load_e2e_rig():
    sys.path.insert(0, str(ROOT / "tests" / "e2e"))
    import e2e_rig

    return e2e_rig


def test_broker_killed_for_10_s_loses_no_job_and_the_daemon_keeps_scanning(tmp_path, redis_server, noise_scan):
    shared = tmp_path / "shared"
    data = shared / "st-a"
    qurl = queue_url(redis_server)
    app = make_app(qurl)
    stages = ["verify", "hold", "contact_sheet"]
    scans = [noise_scan(data, f"B{i}") for i in range(4)]
    for s in scans:
        JobQueue(data).enqueue(s.path, stages)
    env = {"FARM_HOLD_S": "1"}
    workers = [FarmWorker(f"w{i}@farm", qurl, [str(shared)], tmp_path, stages="farm_stages:HOLD", env=env)
               for i in range(2)]
    rig = None
    try:
        rig = _load_e2e_rig().Rig(data, views=3).start()  # the daemon, ready while the workers start
        for w in workers:
            w.wait_ready(app)
        with handover(data, qurl, str(shared), default_stages=stages) as h:
            wait_for(lambda: JobQueue(data).counts()["done"] >= 1, 120, "the batch under way",
                     explain=lambda: farm_picture([data], h, app, workers))
            redis_server.stop()
            down_at = time.monotonic()
            # the daemon scans a seedling meanwhile: queued locally, handed over later
            rig.panel.type_digits("77")
            rig.panel.press("start")
            rig.wait_lcd("Scan complete", timeout_s=240)
            # the hand-over tried, could not reach the broker, and kept the job queued here
            wait_for(lambda: h.stats["send_errors"] >= 1, 20, "a hand-over attempt refused by the dead broker")
            new_job = JobQueue(data).jobs()[-1]
            assert new_job["id"] == 5 and new_job["status"] in ("queued", "running") and 5 not in h.in_flight
            wait_for(lambda: time.monotonic() - down_at >= 10, 11, "10 s of broker outage", poll_s=0.2)
            redis_server.start()
            # deadlines are generous: a worker retries the broker at growing intervals (2, 4, ... 30 s)
            wait_for(lambda: jobs_done(data, 5), 240, "every job, the new scan's too, done after the outage",
                     explain=lambda: farm_picture([data], h, app, workers))
    finally:
        if rig:
            rig.stop()
        for w in workers:
            w.stop()
    folders = [s.path for s in scans] + [Path(j["scan_path"]) for j in JobQueue(data).jobs()[4:]]
    for f in folders:
        for st in stages:  # every stage run once per scan, counted from the stage JSONs
            rec = stage_record(f, st)
            assert rec["status"] == "ok" and rec["attempt"]["earlier"] == [], (f.name, st, rec["attempt"])
