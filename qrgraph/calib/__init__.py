"""Sensor calibration: camera intrinsics from calibration boards."""
