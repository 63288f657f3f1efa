"""The motion corpus: DeepMimic humanoid (MuJoCo), clip loader, FK, checks, references, dataset file.

Importing this package is cheap (numpy only): it holds the types and the file format
(``sdo.data.dataset``); building the corpus is ``sdo.data.build`` (scipy, mujoco, pybullet_data).
"""
from sdo.data.dataset import DatasetError, Layout, MotionDataset, Trajectory

__all__ = ["DatasetError", "Layout", "MotionDataset", "Trajectory"]
