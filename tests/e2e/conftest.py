"""Fixtures of the end-to-end tests; the rig itself lives in e2e_rig.py, importable by the
test modules under any --import-mode (this folder goes on sys.path first)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from e2e_rig import rig_factory  # noqa: E402,F401 - a fixture
