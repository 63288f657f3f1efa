"""The motion corpus: DeepMimic humanoid (MuJoCo), clip loader, FK, checks, references, dataset file.

Importing this package is cheap (numpy only); heavier modules load on use.
"""
from sdo.data.dataset import Layout, MotionDataset, Trajectory, build_dataset, default_dataset_config

__all__ = ["Layout", "MotionDataset", "Trajectory", "build_dataset", "default_dataset_config"]
