"""Tests of the importers (`pipeline.sources`): HDF5 files and ROS bags, well-formed and hostile."""
