"""Reconstruction: from a scan's views and cameras to a clean, metric, aligned, coloured cloud."""
