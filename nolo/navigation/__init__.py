"""Navigation with the context video as a map (NOLO-H).

    odometry    pseudo-odometry from the pseudo labels, and the place model's targets
    graph       the graph of a context video: nodes, walk edges, loop closures, planning
    navigator   HierarchicalNavigator: localise, plan, follow, approach, STOP
"""

from nolo.navigation.graph import ContextGraph, GraphConfig
from nolo.navigation.navigator import HierarchicalNavigator, NavigatorConfig

__all__ = ["ContextGraph", "GraphConfig", "HierarchicalNavigator", "NavigatorConfig"]
