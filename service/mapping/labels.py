"""Object labels from a vocabulary, ranked by the map's own open-vocabulary embedding.

A ``Vocabulary`` is a list of label names and their text embeddings in the map's embedding space (the text
encoder of the map's vision-language encoder, so a label and an object compare exactly as a text query and
an object do). The worker embeds it once when it opens a map (``mapping.labels`` in the config: a named set
or a list); the mapper labels every object it writes, so an object's labels follow its embedding. Nothing
here loads a model: the embeddings are given.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from importlib.resources import files

import numpy as np
from jaxtyping import Float

from service.errors import InvalidInput
from service.mapping.config import LabelsConfig

NYU40: tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror", "floor mat",
    "clothes", "ceiling", "books", "refrigerator", "television", "paper", "towel", "shower curtain", "box",
    "whiteboard", "person", "night stand", "toilet", "sink", "lamp", "bathtub", "bag", "other structure",
    "other furniture", "other prop",
)  # fmt: skip
"""The 40 NYU Depth v2 classes (Gupta et al., 2013), in their standard order."""


@cache
def scannet200() -> tuple[str, ...]:
    """The 200 class names of the ScanNet200 benchmark (Rozenberszki et al., 2022), in its order."""
    text = files("service.mapping").joinpath("data/scannet200.txt").read_text(encoding="utf-8")
    return tuple(line.strip() for line in text.splitlines() if line.strip())


LABEL_SETS: dict[str, Callable[[], tuple[str, ...]]] = {"scannet200": scannet200, "nyu40": lambda: NYU40}
"""Named vocabularies; ``scannet200`` (everyday indoor things) is the default."""

DEFAULT_VOCABULARY = "scannet200"


def label_set(name: str) -> tuple[str, ...]:
    """The labels of a named vocabulary.

    Raises:
        InvalidInput: unknown name.
    """
    if name not in LABEL_SETS:
        raise InvalidInput(f"unknown label set {name!r}; expected one of {sorted(LABEL_SETS)}")
    return LABEL_SETS[name]()


def check_labels(labels: Sequence[str]) -> tuple[str, ...]:
    """Labels as given, checked: 1 to 1000 distinct non-empty texts of at most 200 characters.

    Raises:
        InvalidInput: an empty list, an empty or too long label, or a repeated one.
    """
    out = tuple(labels)
    if not 1 <= len(out) <= 1000:
        raise InvalidInput(f"a vocabulary holds 1 to 1000 labels, got {len(out)}")
    if any(not s.strip() or len(s) > 200 for s in out):
        raise InvalidInput("every label must be non-empty text of at most 200 characters")
    if len(set(out)) != len(out):
        raise InvalidInput("labels must be distinct")
    return out


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """Label names and their unit text embeddings in one map's embedding space."""

    name: str
    """What the labels are: a named set (``scannet200``) or ``custom``; stored beside every label."""
    labels: tuple[str, ...]
    embeddings: Float[np.ndarray, "V E"]
    """Row ``i``: the text embedding of ``labels[i]`` (float32, unit length)."""
    top_k: int = 5
    """How many labels each object keeps, best first."""

    @classmethod
    def embed(
        cls,
        name: str,
        labels: Sequence[str],
        encode_text: Callable[[list[str]], np.ndarray],
        top_k: int = 5,
    ) -> Vocabulary:
        """Embed ``labels`` with a text encoder's ``encode_text``.

        Raises:
            InvalidInput: the labels fail ``check_labels``.
        """
        names = check_labels(labels)
        emb = np.asarray(encode_text(list(names)), dtype=np.float32)
        emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        return cls(name=name, labels=names, embeddings=emb, top_k=min(top_k, len(names)))

    def rank(self, semantic: Float[np.ndarray, "N E"]) -> list[tuple[tuple[str, ...], tuple[float, ...]]]:
        """Each row's ``top_k`` labels and cosine similarities, best first (ties: the vocabulary's order).

        Shapes:
            semantic: (N, E) object embeddings (normalised here) -> N pairs (labels, scores).

        Raises:
            InvalidInput: the embeddings' dimension is not the vocabulary's.
        """
        x = np.asarray(semantic, dtype=np.float32).reshape(len(semantic), -1)
        if x.shape[0] == 0:
            return []
        if x.shape[1] != self.embeddings.shape[1]:
            raise InvalidInput(
                f"object embeddings are {x.shape[1]}-d but the vocabulary {self.name!r} is "
                f"{self.embeddings.shape[1]}-d; expected the map's embedding space"
            )
        x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        sims = x @ self.embeddings.T
        # A stable sort of the negated scores keeps the vocabulary's order among ties.
        order = np.argsort(-sims, axis=1, kind="stable")[:, : self.top_k]
        return [
            (
                tuple(self.labels[int(j)] for j in row),
                tuple(round(float(sims[i, int(j)]), 6) for j in row),
            )
            for i, row in enumerate(order)
        ]


def vocabulary_from_config(
    config: LabelsConfig, encode_text: Callable[[list[str]], np.ndarray]
) -> Vocabulary | None:
    """The map's vocabulary from ``mapping.labels``, embedded with the map's text encoder (``None``: disabled).

    Raises:
        InvalidInput: an unknown set name or an invalid list of labels.
    """
    if not config.enabled:
        return None
    if isinstance(config.vocabulary, str):
        return Vocabulary.embed(config.vocabulary, label_set(config.vocabulary), encode_text, config.top_k)
    return Vocabulary.embed("custom", config.vocabulary, encode_text, config.top_k)
