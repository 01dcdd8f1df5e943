"""Synthetic sample recordings (HDF5 and bags) of the scooping scene, for demos and tests."""
