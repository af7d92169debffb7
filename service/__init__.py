"""Scene-graph-backed open-set semantic mapping service."""

__version__ = "0.1.0"
