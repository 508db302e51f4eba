"""Deployment: a policy object that takes a context video and a goal image."""

from nolo.serving.policy import NoloPolicy, load_image, load_video

__all__ = ["NoloPolicy", "load_image", "load_video"]
