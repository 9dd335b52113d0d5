"""LAMP: an implicit language map for robot navigation.

``lamp_core`` holds the method (geometry, captures, encoders, the language field, the
vMF loss, the topological graph, graph sampling, the planner, map bundles, the
simulator and evaluation). It knows nothing of HTTP, databases or viewers.
"""

__version__ = "0.1.0"
