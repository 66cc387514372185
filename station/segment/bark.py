"""The reconstruction's bark evidence for the stem's course: flagged points join the stem.

The reconstruction flags points (`hidden_stem` in stages/cloud.ply, docs/reconstruction.md)
that it placed by the bark colour seen in the views: 1 inside the needle crown, 2 below
the rim against the soil. They say where the stem runs, but not which surface a point
lies on: on 28 held-out seedlings most crown-flagged points lie within 0.4 mm of a
needle (the needle bases crowd the stem), so calling them stem made the per-point labels
worse (docs/segmentation.md). Hence the segmentation stage writes the network's labels
and carries the flags; the traits stage adds the flagged points to the stem with this
rule before it traces the skeleton (stem length, height from the base).
"""

from __future__ import annotations

import numpy as np

STEM = 1


def with_bark_evidence(labels: np.ndarray, hidden_stem: np.ndarray | None) -> tuple[np.ndarray, int]:
    """(labels with every flagged point called stem, how many flagged points the model had
    not called stem); `hidden_stem` None (a cloud without the field) changes nothing."""
    labels = np.asarray(labels)
    if hidden_stem is None:
        return labels.copy(), 0
    flagged = np.asarray(hidden_stem) > 0
    if flagged.shape != labels.shape:
        raise ValueError(f"hidden_stem: {flagged.shape[0] if flagged.ndim else 0} flags for {len(labels)} points")
    out = labels.copy()
    relabelled = int(np.count_nonzero(flagged & (out != STEM)))
    out[flagged] = STEM
    return out, relabelled
