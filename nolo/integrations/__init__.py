"""Robot integrations: ROS 2 (a node over a pure-Python core) and ROS message conversion."""
