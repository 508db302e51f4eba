"""Offline training of the VN-Bert policy (behaviour cloning + discrete BCQ + temporal coherence)."""

from nolo.training.config import Config, TrainConfig, apply_overrides, make_config
from nolo.training.trainer import Trainer, load_policy, train

__all__ = [
    "Config",
    "TrainConfig", "Trainer", "apply_overrides", "load_policy", "make_config", "train"]
