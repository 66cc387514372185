"""The bark-evidence rule (station/segment/bark.py): flagged points become stem, nothing else changes."""

from __future__ import annotations

import numpy as np
import pytest

from station.segment.bark import with_bark_evidence


def test_flagged_points_become_stem_and_are_counted():
    labels = np.array([0, 2, 2, 1, 0], np.uint8)
    out, added = with_bark_evidence(labels, np.array([0, 1, 0, 1, 2], np.uint8))
    assert out.tolist() == [0, 1, 2, 1, 1] and added == 2
    assert labels.tolist() == [0, 2, 2, 1, 0]  # the input is not changed
    same, none = with_bark_evidence(labels, None)
    assert same.tolist() == labels.tolist() and none == 0


def test_flags_for_another_cloud_are_an_error():
    with pytest.raises(ValueError, match="hidden_stem: 2 flags for 3 points"):
        with_bark_evidence(np.zeros(3, np.uint8), np.zeros(2, np.uint8))
