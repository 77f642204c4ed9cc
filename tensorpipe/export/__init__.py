"""Processed sessions as learning data: LeRobot datasets and robomimic-style HDF5 files."""
