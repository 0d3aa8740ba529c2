"""Artifacts on disk: hloc HDF5 files, text formats, images."""
