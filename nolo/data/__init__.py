"""Datasets of context videos: the on-disk layout, the loader, video I/O and collection."""

from nolo.data.dataset import Dataset, DatasetError, Episode, GoalImage, Labels, SceneRecord

__all__ = ["Dataset", "DatasetError", "Episode", "GoalImage", "Labels", "SceneRecord"]
