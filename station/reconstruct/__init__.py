"""Reconstruction: from a scan's views and cameras to a clean, metric, aligned, coloured cloud.

`views` loads and undistorts images, `masks` separates the plant from the black box,
`carve` carves a voxel volume from silhouettes, `dense` turns a scan's views into the
coloured surface cloud; `sfm` recovers poses from the images when there is no turntable
calibration (and checks them when there is); `clean`, `align` (pot frame), `scale`
(the calibration block), `qc` and `accuracy` finish it; `pipeline` runs them in order
for one scan (docs/reconstruction.md).
"""
