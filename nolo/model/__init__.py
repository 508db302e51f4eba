"""The VN-Bert policy network and its frame encoders."""

from nolo.model.encoders import ENCODERS, FeatureCache, build_encoder, build_goal_encoder, encoder_output_dim
from nolo.model.vn_bert import ContextMemory, StepOutput, VNBert, VNBertConfig, allowed_actions

__all__ = [
    "ENCODERS",
    "ContextMemory",
    "FeatureCache",
    "StepOutput",
    "VNBert",
    "VNBertConfig",
    "allowed_actions",
    "build_encoder",
    "build_goal_encoder",
    "encoder_output_dim",
]
