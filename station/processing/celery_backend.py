"""The Celery back-end: Redis as broker and result backend, one task per scan.

Why Celery and not Dask distributed: the job here is a queue of independent,
minutes-long tasks that must survive a restart of anything. Celery with
`acks_late` on Redis keeps each task in the broker until a worker has finished it
(a killed worker's task is delivered again after the visibility timeout; Redis with
appendonly keeps the queue across a broker restart). Dask's scheduler holds its task
graph in memory: a scheduler restart forgets every queued task, and its strength
(graphs of many small dependent tasks sharing memory) is not what a scan needs.

The task message carries the scan's location and the stage list only (kwargs
`location`, `stages`); the task id is chosen by the station's hand-over
(`<station>/<scan_id>/<job>.<attempt>`). Workers use the solo pool: one worker process
runs one scan at a time; run one worker per core (systemd/station-farm-worker@.service).
"""

from __future__ import annotations

import logging
from typing import Mapping

from station.processing.urls import QueueURL, StorageURL, parse_queue_url

log = logging.getLogger(__name__)

TASK_NAME = "station.process_scan"


def make_app(queue: QueueURL | str, roots: list[StorageURL] | None = None, registry: Mapping | None = None,
             worker: bool = False):
    """A Celery app for this farm. `roots` and `registry` matter only in a worker; a worker
    waits out a broker outage to store its result, the station's side never blocks on one."""
    from celery import Celery

    q = parse_queue_url(queue) if isinstance(queue, str) else queue
    if q.backend != "celery":
        raise ValueError(f"{q.url}: not a Celery queue URL (celery+redis://HOST:PORT/DB)")
    backend = q.broker if worker else f"{__name__}:PollingRedisBackend+{q.broker}"
    app = Celery("station-farm", broker=q.broker, backend=backend, set_as_current=False)
    restore = q.options.get("restore_interval", min(10.0, q.visibility_timeout / 2))
    app.conf.update(
        task_acks_late=True,                 # acknowledged only once the task has run
        task_reject_on_worker_lost=True,     # a killed pool child puts the task back
        worker_prefetch_multiplier=1,        # a busy worker holds no waiting tasks
        task_track_started=True,             # `station status --queue` can say "started"
        task_default_queue=q.queue_name,
        task_serializer="json", result_serializer="json", accept_content=["json"],
        result_expires=q.options.get("result_expires", 7 * 86400),
        broker_transport_options={"visibility_timeout": q.visibility_timeout,
                                  "unacked_restore_interval": restore, "unacked_restore_throttle": 1,
                                  "socket_timeout": 5, "socket_connect_timeout": 3},
        broker_connection_retry=True, broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,  # a worker waits out a broker restart
        broker_connection_timeout=3,
        redis_socket_timeout=5, redis_socket_connect_timeout=3,
        result_backend_transport_options={"retry_policy": {
            "max_retries": 60 if worker else 1, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 2}},
        # the retry policy above covers only the backend's SET; storing a result first reads
        # the old state (GET), and without these a worker's result was lost to an outage
        # (the task then ran again on redelivery). A worker waits; the station asks next round.
        result_backend_always_retry=worker, result_backend_max_retries=float("inf") if worker else 0,
        result_backend_base_sleep_between_retries_ms=200, result_backend_max_sleep_between_retries_ms=2000,
        task_publish_retry_policy={"max_retries": 2, "interval_start": 0, "interval_step": 0.2,
                                   "interval_max": 0.5},
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        worker_cancel_long_running_tasks_on_connection_loss=False,
    )
    app.conf.station_queue = q
    app.conf.station_roots = list(roots or [])

    @app.task(name=TASK_NAME, bind=True)
    def process_scan(self, location: str, stages: list[str]) -> dict:
        from station.processing.task import run_task

        import os

        delivery = _count_delivery(self.app, self.request.id)
        return run_task(location, stages, self.app.conf.station_roots, self.request.id, delivery, registry,
                        worker=f"{self.request.hostname}:{os.getpid()}")

    return app


def _polling_backend_class():
    from celery.backends.redis import RedisBackend

    class PollingRedisBackend(RedisBackend):
        """The station's result backend: the hand-over polls task states (one GET per
        task and round) and never waits on a result, so sending a task subscribes to
        nothing. Celery's default subscribes to a channel per sent task; after a broker
        outage that subscriber gave up ("The Celery application must be restarted")
        and logged so on every hand-over attempt."""

        def on_task_call(self, producer, task_id):
            pass

    return PollingRedisBackend


def __getattr__(name):  # the class is made on first use: importing this module needs no celery
    if name == "PollingRedisBackend":
        cls = globals()[name] = _polling_backend_class()
        return cls
    raise AttributeError(name)


def _count_delivery(app, task_id: str) -> int:
    """Which delivery of this task this is (1, 2, ...): counted in Redis, since a task that
    is delivered again after a worker was killed looks the same as the first."""
    try:
        client = app.backend.client
        key = f"station-farm:deliveries:{task_id}"
        n = int(client.incr(key))
        client.expire(key, 30 * 86400)
        return n
    except Exception as e:  # the count is a record, not a lock: never fail the task over it
        log.warning("task %s: cannot count deliveries: %s", task_id, e)
        return 0


def send(app, task_id: str, location: str, stages: list[str]):
    """Hand one scan to the farm (raises if the broker cannot take it)."""
    return app.send_task(TASK_NAME, kwargs={"location": location, "stages": list(stages)}, task_id=task_id,
                         queue=app.conf.station_queue.queue_name, retry=True)


def run_worker(app, worker_name: str | None = None, loglevel: str = "INFO") -> int:
    """Run a Celery worker in this process (solo pool: one scan at a time)."""
    argv = ["worker", "--pool", "solo", "--concurrency", "1", "--without-gossip", "--without-mingle",
            "--loglevel", loglevel, "-Q", app.conf.station_queue.queue_name]
    if worker_name:
        argv += ["--hostname", worker_name]
    app.worker_main(argv)
    return 0


def farm_state(app, timeout_s: float = 1.0) -> dict:
    """What the farm looks like from here: broker reachable, waiting tasks, live workers."""
    out: dict = {"broker": app.conf.broker_url}
    try:
        with app.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=timeout_s)
            client = conn.default_channel.client
            out["waiting"] = int(client.llen(app.conf.station_queue.queue_name))
            out["unacked"] = int(client.hlen("unacked"))
        out["reachable"] = True
    except Exception as e:
        return {**out, "reachable": False, "error": f"{type(e).__name__}: {e}"}
    try:
        replies = app.control.ping(timeout=timeout_s) or []
        out["workers"] = sorted(name for r in replies for name in r)
    except Exception as e:
        out["workers_error"] = str(e)
    return out


def task_state(app, task_id: str) -> tuple[str, object]:
    """(state, result or error) of one task from the result backend."""
    r = app.AsyncResult(task_id)
    state = r.state
    return state, (r.result if state in ("SUCCESS", "FAILURE") else None)


def _message_task(raw) -> dict | None:
    import json

    try:
        msg = json.loads(raw)
        if isinstance(msg, list):  # the unacked hash holds [message, exchange, routing key]
            msg = msg[0]
        headers = msg.get("headers") or {}
        return {"task": headers.get("id"), "kwargs": headers.get("kwargsrepr")}
    except (ValueError, TypeError, AttributeError, IndexError):
        return None


def broker_task_ids(app) -> set[str]:
    """The ids of every task the broker holds: waiting in the queue or delivered to a
    worker and not yet acknowledged (acks_late: a running task's message stays there)."""
    with app.connection_for_write() as conn:
        client = conn.default_channel.client
        raws = list(client.lrange(app.conf.station_queue.queue_name, 0, -1))
        raws += list(client.hgetall("unacked").values())
    return {t["task"] for t in map(_message_task, raws) if t and t["task"]}


def farm_tasks(app, limit: int = 200) -> list[dict]:
    """The tasks in the broker: waiting in the queue, or delivered to a worker and not
    yet acknowledged (running, or left by a killed worker), each with its result state."""
    out = []
    with app.connection_for_write() as conn:
        client = conn.default_channel.client
        waiting = client.lrange(app.conf.station_queue.queue_name, 0, limit - 1)
        delivered = list(client.hgetall("unacked").values())[:limit]
    for where, raws in (("delivered", delivered), ("waiting", waiting)):
        for raw in raws:
            t = _message_task(raw)
            if t and t["task"]:
                try:
                    t["state"] = app.AsyncResult(t["task"]).state
                except Exception:
                    t["state"] = "unknown"
                out.append({**t, "where": where})
    return out
