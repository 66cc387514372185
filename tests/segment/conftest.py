"""A tiny training-data folder and a tiny trained model, shared by the segmentation tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_sim.world.surface_dataset import make_folder

TINY = ["--points", "256", "--width", "0.25", "--batch", "2", "--no-full-val"]


@pytest.fixture(scope="session")
def tiny_args() -> list[str]:
    return list(TINY)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """3 train and 2 val surface-sampled seedlings of 3000 points (seeds from the train/val ranges)."""
    return make_folder(tmp_path_factory.mktemp("segdata"), {"train": [1000, 1001, 1002], "val": [2000, 2001]},
                       n=3000)


@pytest.fixture(scope="session")
def tiny_model(tiny_data, tmp_path_factory) -> Path:
    """A station model trained for 3 steps (not a useful model: it keeps the training honest)."""
    pytest.importorskip("torch")
    from station.cli import main

    out = tmp_path_factory.mktemp("tiny_model")
    rc = main(["train", "segmentation", "--data", str(tiny_data), "--out", str(out), "--epochs", "2",
               "--max-steps", "3", "--seed", "5", *TINY])
    assert rc == 0
    return out
