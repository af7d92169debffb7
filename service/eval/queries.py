"""Open-vocabulary queries judged on labelled real objects: does a plain text query put the object among the
top k hits?

A label is drawn by hand: a frame of the sequence, a pixel box around the object, the text that names it and
a radius. Its world-frame centroid is the median of the frame's depth under the box, lifted through the
frame's pose (``centroid_under_box``): colour and depth of real sensors are not registered and have holes, so
a median of whatever the box covers is what is robust. A map object is a hit for a label when its centroid is
within the label's radius of the label's centroid.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

from service.errors import InvalidInput
from service.records import Frame

LABELS_VERSION = 1


@dataclass(frozen=True)
class LabelledObject:
    """One hand-labelled real object."""

    name: str
    """Unique name in the set (``mug-left``)."""
    query: str
    """The plain text query that names it (``a mug``)."""
    frame: int
    """Index of the frame (in source order) the box is drawn on."""
    box: tuple[int, int, int, int]
    """Pixel box (u0, v0, u1, v1), exclusive far sides."""
    radius: float
    """A map object whose centroid is this close (metres) to ``centroid`` is this object."""
    centroid: tuple[float, float, float]
    """World-frame centroid: the median depth point under ``box`` (``centroid_under_box``)."""


def centroid_under_box(
    frame: Frame, box: Sequence[int], colour_camera: tuple[np.ndarray, float] | None = None
) -> Float[np.ndarray, "3"]:
    """The median of the world points of the pixels with depth inside ``box`` (u0, v0, u1, v1).

    With ``colour_camera`` = (K_color, baseline), the box is drawn on the colour camera's own image, not
    registered with the depth (``service.sources.files.register_colour_by_depth``): the pixels taken are
    those with depth whose colour pixel lies in the box.

    Raises:
        InvalidInput: the box is empty, outside the image, or holds no depth.
    """
    u0, v0, u1, v1 = (int(x) for x in box)
    h, w = frame.depth.shape
    if not (0 <= u0 < u1 <= w and 0 <= v0 < v1 <= h):
        raise InvalidInput(f"box {tuple(box)} is empty or outside the {w}x{h} image")
    K = np.asarray(frame.K, np.float64)
    z = np.nan_to_num(np.asarray(frame.depth, np.float64))
    vs, us = np.nonzero(z > 0)
    zz = z[vs, us]
    if colour_camera is None:
        uc, vc = us.astype(np.float64), vs.astype(np.float64)
    else:
        Kc, baseline = np.asarray(colour_camera[0], np.float64), float(colour_camera[1])
        uc = Kc[0, 0] * ((us - K[0, 2]) / K[0, 0] + baseline / zz) + Kc[0, 2]
        vc = Kc[1, 1] * (vs - K[1, 2]) / K[1, 1] + Kc[1, 2]
    inside = (uc >= u0) & (uc < u1) & (vc >= v0) & (vc < v1)
    if not inside.any():
        raise InvalidInput(f"box {tuple(box)} of frame {frame.frame_idx} holds no depth")
    us, vs, zz = us[inside], vs[inside], zz[inside]
    x = (us - K[0, 2]) * zz / K[0, 0]
    y = (vs - K[1, 2]) * zz / K[1, 1]
    cam = np.stack([x, y, zz, np.ones_like(zz)], axis=1)
    world = (np.asarray(frame.T_world_cam, np.float64) @ cam.T).T[:, :3]
    return np.median(world, axis=0)


def label_source_options(path: Path) -> dict[str, object]:
    """The source options the labels were drawn with (``source_options`` of the file; empty when none):
    for a sequence whose colour and depth are not registered, the colour camera (``color_intrinsics``,
    ``color_baseline``) with which the boxes, drawn on the colour images, find their depth.

    Raises:
        InvalidInput: ``source_options`` is not an object.
    """
    data = json.loads(Path(path).read_text())
    opts = data.get("source_options", {}) if isinstance(data, dict) else {}
    if not isinstance(opts, dict):
        raise InvalidInput(f"labels file {path}: source_options must be an object")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in opts.items()}


def colour_camera(options: dict[str, object]) -> tuple[np.ndarray, float] | None:
    """(K_color, baseline) from source options with ``color_intrinsics`` (None without)."""
    ci = options.get("color_intrinsics")
    if ci is None:
        return None
    if not isinstance(ci, (list, tuple)) or len(ci) != 4:
        raise InvalidInput(f"color_intrinsics must be [fx, fy, cx, cy], got {ci!r}")
    fx, fy, cx, cy = (float(v) for v in ci)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    baseline = options.get("color_baseline", 0.0)
    if not isinstance(baseline, (int, float)):
        raise InvalidInput(f"color_baseline must be a number of metres, got {baseline!r}")
    return K, float(baseline)


def load_labels(path: Path) -> tuple[str, list[LabelledObject]]:
    """(source the labels were drawn on, labels) from a labels JSON file.

    Raises:
        InvalidInput: missing file, wrong version, missing or malformed fields, duplicate names.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidInput(f"labels file {p} does not exist")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"labels file {p} is not JSON: {exc}") from exc
    if not isinstance(data, dict) or data.get("version") != LABELS_VERSION:
        raise InvalidInput(f"labels file {p}: expected an object with version {LABELS_VERSION}")
    out: list[LabelledObject] = []
    for i, row in enumerate(data.get("objects", [])):
        try:
            box = tuple(int(v) for v in row["box"])
            centroid = tuple(float(v) for v in row["centroid"])
            obj = LabelledObject(
                name=str(row["name"]),
                query=str(row["query"]),
                frame=int(row["frame"]),
                box=box,  # type: ignore[arg-type]
                radius=float(row["radius"]),
                centroid=centroid,  # type: ignore[arg-type]
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInput(
                f"labels file {p}, object {i}: {exc!r} (needs name, query, frame, box, radius, centroid)"
            ) from exc
        if len(obj.box) != 4 or len(obj.centroid) != 3 or obj.radius <= 0 or not obj.query.strip():
            raise InvalidInput(
                f"labels file {p}, object {obj.name!r}: box needs 4 values, centroid 3, radius > 0"
            )
        out.append(obj)
    names = [o.name for o in out]
    if len(set(names)) != len(names) or not out:
        raise InvalidInput(f"labels file {p}: names must be unique and there must be at least one object")
    return str(data.get("source", "")), out


@dataclass(frozen=True)
class QueryResult:
    """How one label's query ranked the map's objects."""

    name: str
    query: str
    rank: int | None
    """1-based rank of the first hit among all objects (``None``: no object is within the radius)."""
    top_ids: tuple[str, ...]
    """Ids of the top-k objects, best first."""
    top_scores: tuple[float, ...]
    nearest_m: float
    """Distance from the label's centroid to the nearest object centroid (metres)."""


def rank_queries(
    object_ids: Sequence[str],
    centroids: Float[np.ndarray, "N 3"],
    embeddings: Float[np.ndarray, "N E"],
    text_embeddings: Float[np.ndarray, "L E"],
    labels: Sequence[LabelledObject],
    k: int = 3,
) -> list[QueryResult]:
    """Ranks every object by cosine similarity to each label's text embedding (as the API's text query
    does) and finds where the labelled object comes.

    Shapes:
        centroids: (N, 3), embeddings: (N, E), text_embeddings: (L, E), one row per label
    """
    if len(labels) != len(text_embeddings):
        raise InvalidInput(f"{len(labels)} labels but {len(text_embeddings)} text embeddings")
    if len(object_ids) != len(centroids) or len(object_ids) != len(embeddings):
        raise InvalidInput("object ids, centroids and embeddings differ in length")
    E = np.asarray(embeddings, np.float64)
    E = E / np.maximum(np.linalg.norm(E, axis=1, keepdims=True), 1e-12)
    T = np.asarray(text_embeddings, np.float64)
    T = T / np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
    sims = E @ T.T if len(E) else np.zeros((0, len(T)))
    results = []
    for j, lab in enumerate(labels):
        order = np.argsort(-sims[:, j], kind="stable")
        dist = np.linalg.norm(np.asarray(centroids, np.float64) - np.asarray(lab.centroid), axis=1)
        hits = np.nonzero(dist[order] <= lab.radius)[0]
        results.append(
            QueryResult(
                name=lab.name,
                query=lab.query,
                rank=int(hits[0]) + 1 if len(hits) else None,
                top_ids=tuple(str(object_ids[i]) for i in order[:k]),
                top_scores=tuple(float(sims[i, j]) for i in order[:k]),
                nearest_m=float(dist.min()) if len(dist) else float("inf"),
            )
        )
    return results
