"""Perception: segmentation, features, 3D segments. Imports neither Neo4j nor FastAPI."""
