"""Technician calibration: camera intrinsics, turntable axis, metric scale check.

Each routine detects, solves, checks the result against the station config's physical
bounds, and stores a versioned JSON (+ PNG report) under `<data_dir>/calibration/`.
"""
