"""The calibration tests' helpers (phenoarch.py: the PhenoArch cabin's data) are importable
by the test modules under any --import-mode: this folder goes on sys.path first."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
