"""Before a scan: which calibration each camera uses, and what is wrong with it.

Why here: whether a calibration is missing, too old or unreadable is the calibration
package's knowledge (station/calibration/store.py keeps the versions); the daemon only
records the answer with the scan and shows the first warning on the panel.
"""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger("station.calibration")


def calibration_for_scan(data_dir: Path, cameras: list[str], max_age_days: float,
                         now: float) -> tuple[dict, dict[str, bytes]]:
    """calibration.json's record for a new scan (ids, warnings: none / too old /
    unreadable) and the byte-for-byte copies of those versions for the scan folder
    (station.scan.folder.calibration_record). Warnings are logged, never raised: a scan
    without calibration is still a scan (its stages use the nominal cameras)."""
    from station.scan.folder import calibration_record

    doc, files = calibration_record(data_dir, cameras, max_age_days, now)
    for w in doc["warnings"]:
        log.warning("calibration: %s", w)
    return doc, files
