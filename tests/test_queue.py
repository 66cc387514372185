"""The durable job queue: claims, leases, retries, stage checkpoints, two real processes."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from station.clock import VirtualClock
from station.queue import JobQueue, LeaseLost


@pytest.fixture
def clock():
    return VirtualClock(start=1_800_000_000.0)


@pytest.fixture
def q(tmp_path, clock):
    return JobQueue(tmp_path, clock=clock, max_attempts=3, retry_delay_s=5.0)


def test_enqueue_is_idempotent_and_claims_go_oldest_first(q, tmp_path):
    a = q.enqueue(tmp_path / "scans/a")
    b = q.enqueue(tmp_path / "scans/b", stages=["verify"])
    assert q.enqueue(tmp_path / "scans/a") == a and len(q.jobs()) == 2
    j1 = q.claim("w1", 30)
    j2 = q.claim("w2", 30)
    assert (j1.id, j2.id) == (a, b) and j2.stages == ["verify"] and j1.stages is None
    assert j1.scan_path == (tmp_path / "scans/a").resolve() and j1.attempts == 1
    assert q.claim("w3", 30) is None
    q.complete(a, "w1")
    assert q.job(a)["status"] == "done" and q.counts() == {"queued": 0, "running": 1, "done": 1, "failed": 0}
    with pytest.raises(LeaseLost, match="no longer held by worker 'w1'"):
        q.complete(b, "w1")


def test_expired_lease_makes_the_job_retryable_and_the_old_worker_loses_it(q, clock, tmp_path):
    jid = q.enqueue(tmp_path / "s")
    q.claim("w1", 10)
    clock.advance(8)
    q.heartbeat(jid, "w1", 10)  # renewed: still held at t+15
    clock.advance(7)
    assert q.claim("w2", 10) is None
    clock.advance(4)  # 11 s after the last heartbeat: w1 counts as dead
    job = q.claim("w2", 10)
    assert job.id == jid and job.attempts == 2 and job.worker_id == "w2"
    assert "lease expired: worker w1" in q.job(jid)["errors"][0]["error"]
    with pytest.raises(LeaseLost):
        q.heartbeat(jid, "w1", 10)
    q.complete(jid, "w2")
    assert q.job(jid)["status"] == "done"


def test_fail_with_retry_waits_then_gives_up_after_max_attempts(q, clock, tmp_path):
    jid = q.enqueue(tmp_path / "s")
    for attempt in (1, 2):
        job = q.claim("w", 30)
        assert job.attempts == attempt
        q.fail(jid, "w", f"boom {attempt}", retry=True)
        assert q.job(jid)["status"] == "queued" and q.claim("w", 30) is None  # backing off
        clock.advance(5.1)
    q.claim("w", 30)
    q.fail(jid, "w", "boom 3", retry=True)
    j = q.job(jid)
    assert j["status"] == "failed" and [e["error"] for e in j["errors"]] == ["boom 1", "boom 2", "boom 3"]
    assert j["last_error"] == "boom 3" and j["finished_at"] is not None


def test_fail_without_retry_is_final(q, tmp_path):
    jid = q.enqueue(tmp_path / "s")
    q.claim("w", 30)
    q.fail(jid, "w", "corrupt image", retry=False)
    assert q.job(jid)["status"] == "failed" and q.claim("w", 30) is None


def test_a_job_that_keeps_killing_its_worker_fails_after_max_attempts(q, clock, tmp_path):
    jid = q.enqueue(tmp_path / "s")
    for _ in range(3):
        assert q.claim("w", 1) is not None
        clock.advance(2)
    assert q.claim("w", 1) is None
    j = q.job(jid)
    assert j["status"] == "failed" and len(j["errors"]) == 3


def test_finish_stage_is_kept_across_a_retry(q, clock, tmp_path):
    jid = q.enqueue(tmp_path / "s")
    q.claim("w1", 5)
    q.finish_stage(jid, "verify", {"wall_s": 0.4}, worker_id="w1")
    clock.advance(6)
    job = q.claim("w2", 5)
    assert job.finished_stages == ["verify"] and job.timings == {"verify": {"wall_s": 0.4}}


def test_a_worker_that_lost_its_lease_cannot_finish_a_stage(q, clock, tmp_path):
    jid = q.enqueue(tmp_path / "s")
    q.claim("w1", 5)
    clock.advance(6)
    q.claim("w2", 5)  # w1's lease ran out: w2 runs the job now
    with pytest.raises(LeaseLost, match="no longer held by worker 'w1'"):
        q.finish_stage(jid, "verify", {"wall_s": 9.9}, worker_id="w1")
    assert q.job(jid)["finished_stages"] == [] and q.job(jid)["timings"] == {}
    q.finish_stage(jid, "verify", {"wall_s": 0.4}, worker_id="w2")
    assert q.job(jid)["finished_stages"] == ["verify"]


def test_release_and_requeue(q, tmp_path):
    jid = q.enqueue(tmp_path / "s")
    q.claim("w", 5)
    q.finish_stage(jid, "verify", {}, worker_id="w")
    q.finish_stage(jid, "contact_sheet", {}, worker_id="w")
    q.release(jid, "w")
    j = q.job(jid)
    assert j["status"] == "queued" and j["attempts"] == 0
    job = q.claim("w", 5)
    q.complete(jid, "w")
    q.requeue(jid, from_stage="contact_sheet", stage_order=["verify", "contact_sheet"])
    job = q.claim("w", 5)
    assert job.finished_stages == ["verify"]
    with pytest.raises(ValueError, match="unknown stage"):
        q.requeue(jid, from_stage="nope", stage_order=["verify"])


def test_two_processes_never_claim_the_same_job(tmp_path):
    q = JobQueue(tmp_path)
    ids = [q.enqueue(tmp_path / f"scans/s{i:02d}") for i in range(40)]
    script = textwrap.dedent(f"""
        import json, sys
        from station.queue import JobQueue
        q = JobQueue({str(tmp_path)!r})
        got = []
        while (job := q.claim(sys.argv[1], 60)) is not None:
            got.append(job.id)
            q.complete(job.id, sys.argv[1])
        print(json.dumps(got))
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script, f"w{i}"], stdout=subprocess.PIPE, text=True)
             for i in range(2)]
    got = [json.loads(p.communicate(timeout=60)[0]) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert not set(got[0]) & set(got[1])
    assert sorted(got[0] + got[1]) == ids
    assert all(j["status"] == "done" and j["attempts"] == 1 for j in q.jobs())
