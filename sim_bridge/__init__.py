"""The physics process: the only importer of pybullet."""
