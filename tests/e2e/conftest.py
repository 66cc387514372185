"""Fixtures of the end-to-end tests (the rig itself lives in e2e_rig.py)."""

from e2e_rig import rig_factory  # noqa: F401 - a fixture
