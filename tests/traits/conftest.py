"""The traits tests' helpers (shapes.py) are importable under any --import-mode: this
folder goes on sys.path first."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
