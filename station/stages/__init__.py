"""The worker's processing stages, in order, as a registry.

Each stage reads the scan folder (and the files of earlier stages) and writes its own
outputs under `stages/`, plus `stages/<name>.json`: what it did (parameters, counts,
messages) and how long it took. Later issues add reconstruct / segment / traits /
report by adding entries to STAGES; the worker and `station process` pick them up.
"""

from __future__ import annotations

import logging
import os
import resource
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

from station.atomic import write_json_atomic
from station.scan.folder import ScanFolder

log = logging.getLogger(__name__)


class StageFailed(Exception):
    """The stage ran and found the scan unusable (retrying will not help).

    `result` is what the stage found (it is still written to its JSON)."""

    def __init__(self, message: str, result: dict | None = None):
        super().__init__(message)
        self.result = result or {}


@dataclass
class StageContext:
    folder: ScanFolder
    log: logging.Logger = field(default_factory=lambda: log)

    @property
    def out_dir(self):
        d = self.folder.path / "stages"
        d.mkdir(exist_ok=True)
        return d

    def profile(self):
        """The profile the scan was made with (its copy in the folder)."""
        from station.config import load_profile

        return load_profile(self.folder.path / "profile.yaml")

    def station(self):
        from station.config import load_station

        return load_station(self.folder.path / "station.yaml")

    def cameras(self):
        """Every image's camera, from the scan folder only (station.scan.cameras.scan_cameras)."""
        from station.scan.cameras import scan_cameras

        return scan_cameras(self.folder)


@dataclass(frozen=True)
class Stage:
    name: str
    run: Callable[[StageContext], dict]  # returns {"params": ..., "counts": ..., "messages": [...], ...}
    description: str = ""
    record: str | None = None  # the JSON's name under stages/ when not <name>.json


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _reset_peak_rss() -> bool:
    """Start a new peak-memory window for this process (Linux: writing 5 to clear_refs
    resets VmHWM, the resident high-water mark, which is also what ru_maxrss reads: after
    this a process's ru_maxrss no longer covers its earlier stages); False where that is
    not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb(window: bool) -> float | None:
    """The process's resident high-water mark in MB: since `_reset_peak_rss()` when
    `window`, else over its whole life (ru_maxrss, which nothing can reset)."""
    if window:
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return round(int(line.split()[1]) / 1024.0, 1)
        except (OSError, ValueError, IndexError):
            pass
    return None


def run_stage(folder: ScanFolder, stage: Stage, attempt: dict | None = None) -> dict:
    """Run one stage and write stages/<name>.json (also when it fails). Returns the record.

    `attempt` (which job attempt / farm task delivery runs it) goes into the JSON as is."""
    ctx = StageContext(folder)
    window = _reset_peak_rss()
    started, t0, c0 = time.time(), time.perf_counter(), _cpu_s()
    status, error = "ok", None
    try:
        result = stage.run(ctx)
    except StageFailed as e:
        status, error, result = "failed", str(e), e.result
        raise_after = e
    else:
        raise_after = None
    record = {"stage": stage.name, "status": status, "started_at": started,
              "wall_s": round(time.perf_counter() - t0, 6), "cpu_s": round(_cpu_s() - c0, 6),
              "pid": os.getpid(), **result}
    peak = _peak_rss_mb(window)
    if peak is not None:  # the stage's own peak (its process's memory included, not only its own)
        record["peak_rss_mb"] = peak
    if error:
        record["error"] = error
    if attempt is not None:
        record["attempt"] = attempt
    write_json_atomic(ctx.out_dir / f"{stage.record or stage.name}.json", record)
    log.info("stage %s on %s: %s in %.2f s", stage.name, folder.path.name, status, record["wall_s"])
    if raise_after is not None:
        raise raise_after
    return record


def record_file(name: str, stages: Mapping[str, Stage] | None = None) -> str:
    """The file under stages/ that holds stage `name`'s record (`<record or name>.json`)."""
    stage = (STAGES if stages is None else stages).get(name)
    return f"{(stage.record if stage is not None and stage.record else name)}.json"


def stage_order(names: list[str] | None = None, stages: Mapping[str, Stage] | None = None) -> list[str]:
    stages = STAGES if stages is None else stages
    names = list(stages) if names is None else list(names)
    unknown = [n for n in names if n not in stages]
    if unknown:
        raise KeyError(f"unknown stage(s) {', '.join(unknown)}; stages are: {', '.join(stages)}")
    return names


def run_stages(folder: ScanFolder, from_stage: str | None = None, only: list[str] | None = None,
               stages: Mapping[str, Stage] | None = None,
               on_stage: Callable[[str, dict | None], None] | None = None) -> list[dict]:
    """Run the stages in order (from `from_stage` on, or just `only`); stops at the first
    failure. `on_stage(name, None)` is told before each stage runs and `on_stage(name,
    record)` after it succeeded (a command's progress)."""
    stages = STAGES if stages is None else stages
    names = stage_order(only, stages)
    if from_stage is not None:
        if from_stage not in names:
            raise KeyError(f"unknown stage {from_stage!r}; stages are: {', '.join(names)}")
        names = names[names.index(from_stage):]
    out = []
    for n in names:
        if on_stage is not None:
            on_stage(n, None)
        out.append(run_stage(folder, stages[n]))
        if on_stage is not None:
            on_stage(n, out[-1])
    return out


def _registry() -> dict[str, Stage]:
    from station.stages import contact_sheet, reconstruction, segmentation, traits, verify

    found = (verify.STAGE, contact_sheet.STAGE, reconstruction.STAGE, segmentation.STAGE, traits.STAGE)
    return {s.name: s for s in found}


STAGES: dict[str, Stage] = _registry()

__all__ = ["STAGES", "Stage", "StageContext", "StageFailed", "run_stage", "run_stages", "stage_order"]
