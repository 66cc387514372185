"""What one farm task does, whatever engine delivered it.

A task is the scan's location and the stage list, nothing else. It is delivered at
least once: a worker killed mid-stage leaves the task unacknowledged and the engine
delivers it again; a stage finished by an earlier delivery of the same task (its
`stages/<name>.json` says `ok` and names this task) is skipped, so the retry goes on
from the last finished stage. Every stage's JSON carries `attempt`: the task, which
delivery, which worker, and the attempts that wrote this stage before (so duplicate
runs can be counted from the JSONs alone).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from typing import Mapping

from station.processing.storage import LocationRefused, roots_from, work_copy
from station.processing.urls import StorageURL

log = logging.getLogger(__name__)

# how many earlier attempts a stage JSON keeps (a scan reprocessed a hundred times stays small)
MAX_EARLIER = 20


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _old_record(path) -> dict:
    try:
        rec = json.loads(path.read_text())
        return rec if isinstance(rec, dict) else {}
    except (OSError, ValueError):
        return {}


def run_task(location: str, stages: list[str], roots: list[StorageURL] | list[str], task_id: str,
             delivery: int = 1, registry: Mapping | None = None, worker: str | None = None) -> dict:
    """Run `stages` on the scan at `location`; returns {status, stages: {name: {...}}, ...}.

    status is "done", or "failed" when a stage found the scan unusable (StageFailed: no
    retry will help); a refused location or unknown stage is "refused". Anything else
    raises, and the engine records the failure (the station retries it)."""
    from station.scan.folder import ScanFolder, ScanFolderError
    from station.stages import STAGES, StageFailed, run_stage

    registry = STAGES if registry is None else registry
    roots = [r if isinstance(r, StorageURL) else roots_from([r])[0] for r in roots]
    out = {"task": task_id, "location": location, "delivery": delivery, "worker": worker or worker_name(),
           "stages": {}, "skipped": []}
    if not isinstance(stages, list) or not all(isinstance(s, str) for s in stages):
        return {**out, "status": "refused", "error": f"stages must be a list of names, got {stages!r}"}
    unknown = [s for s in stages if s not in registry]
    if unknown:
        return {**out, "status": "refused",
                "error": f"unknown stage(s) {', '.join(unknown)}; this worker has {', '.join(registry)}"}
    try:
        with work_copy(location, roots) as work:
            folder = ScanFolder.open(work.path)
            for name in stages:
                jpath = work.path / "stages" / f"{name}.json"
                old = _old_record(jpath)
                prev = old.get("attempt") if isinstance(old.get("attempt"), dict) else None
                if old.get("status") == "ok" and prev and prev.get("task") == task_id:
                    out["skipped"].append(name)  # finished by an earlier delivery of this task
                    out["stages"][name] = {k: old.get(k) for k in ("wall_s", "cpu_s", "status")} | {
                        "attempt": prev}
                    continue
                earlier = []
                if prev:
                    earlier = (prev.get("earlier") or [])[-(MAX_EARLIER - 1):] + [
                        {k: v for k, v in prev.items() if k != "earlier"}]
                attempt = {"task": task_id, "delivery": delivery, "worker": out["worker"],
                           "started_at": time.time(), "earlier": earlier}
                try:
                    rec = run_stage(folder, registry[name], attempt=attempt)
                except StageFailed as e:
                    work.push_stage(name)
                    out["stages"][name] = {"status": "failed", "attempt": attempt}
                    return {**out, "status": "failed", "error": f"stage {name}: {e}"}
                work.push_stage(name)
                out["stages"][name] = {"wall_s": rec["wall_s"], "cpu_s": rec["cpu_s"], "status": "ok",
                                       "attempt": attempt}
    except ScanFolderError as e:
        return {**out, "status": "failed", "error": f"cannot open the scan: {e}"}
    except LocationRefused as e:
        log.error("task %s refused: %s", task_id, e)
        return {**out, "status": "refused", "error": str(e)}
    return {**out, "status": "done"}
