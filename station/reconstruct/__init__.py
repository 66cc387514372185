"""Reconstruction: from a scan's views to a dense, coloured point cloud (docs/reconstruction.md).

`views` loads and undistorts images, `masks` separates the plant from the black box,
`carve` carves a voxel volume from silhouettes, `dense` turns a scan's views into the
coloured surface cloud the later stages clean, align and measure.
"""
