"""Named label sets for labelling objects against prompts."""

from __future__ import annotations

NYU40: tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror", "floor mat",
    "clothes", "ceiling", "books", "refrigerator", "television", "paper", "towel", "shower curtain", "box",
    "whiteboard", "person", "night stand", "toilet", "sink", "lamp", "bathtub", "bag", "other structure",
    "other furniture", "other prop",
)  # fmt: skip
"""The 40 NYU Depth v2 classes (Gupta et al., 2013), in their standard order."""

LABEL_SETS: dict[str, tuple[str, ...]] = {"nyu40": NYU40}
