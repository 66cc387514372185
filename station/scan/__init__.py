"""Scan folders: images, per-view metadata, manifest, status; recovery after a crash."""

from station.scan.folder import (ScanFolder, ScanFolderError, ScanWriteError, find_interrupted,
                                 sanitize_plant_id)
from station.scan.manifest import ManifestError

__all__ = ["ScanFolder", "ScanFolderError", "ScanWriteError", "ManifestError", "find_interrupted",
           "sanitize_plant_id"]
