"""Organ segmentation of a seedling cloud: pot (0), stem (1), leaf (2), with onnxruntime.

`segment_cloud(points, colours, model="station")` labels every point with a model shipped
in station/segment/models/ (docs/segmentation.md); torch is needed only to train them
(station/train/, the `train` extra).
"""

from station.segment.infer import CLASS_COLOURS, CLASS_NAMES, SegmentResult, load_model, segment_cloud
from station.segment.prep import SegmentationInputError

__all__ = ["CLASS_COLOURS", "CLASS_NAMES", "SegmentResult", "SegmentationInputError", "load_model",
           "segment_cloud"]
