"""Reconstruction: from a scan folder's images to a metric point cloud."""
