"""Deployment: a policy object that takes a context video and a goal image.

NoloPolicy (nolo.serving.policy) is the one policy of a trained run, used by evaluation too;
NoloNetwork (nolo.serving.network) is the network it drives.
"""

from nolo.serving.network import NoloNetwork
from nolo.serving.policy import NoloPolicy, load_image, load_video, select_action

__all__ = ["NoloNetwork", "NoloPolicy", "load_image", "load_video", "select_action"]
