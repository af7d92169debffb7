"""Map export as a binary PLY point cloud: one point per occupied voxel centre, coloured by instance.

The ``instance`` field of a point is the number of its object (``O12`` -> 12, ``service.ids``), so a point
names the object in the map, the API and Cypher; the colour is a function of that number alone, so an object
keeps its colour from one export to the next. The ``label`` field indexes the header's ``label K NAME`` lines:
the object's best label of the map's vocabulary as it stands now (labels have no history, so an export as of
a past frame carries today's label of each object).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import Int, UInt8

from service.ids import object_seq

if TYPE_CHECKING:
    from service.store.reader import MapReader


def instance_colours(n: int) -> UInt8[np.ndarray, "n 3"]:
    """Distinct, deterministic colours: golden-ratio hues at full saturation.

    Shapes:
        -> (n, 3) uint8 RGB.
    """
    h = (np.arange(n) * 0.618033988749895) % 1.0
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    v, s = 0.95, 0.8
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack([np.full(n, v), t, np.full(n, p)], 1),
            np.stack([q, np.full(n, v), np.full(n, p)], 1),
            np.stack([np.full(n, p), np.full(n, v), t], 1),
            np.stack([np.full(n, p), q, np.full(n, v)], 1),
            np.stack([t, np.full(n, p), np.full(n, v)], 1),
            np.stack([np.full(n, v), np.full(n, p), q], 1),
        ],
        0,
    )
    rgb = table[i, np.arange(n)] if n else np.zeros((0, 3))
    return np.round(rgb * 255).astype(np.uint8)


def ply_bytes(
    objects: Sequence[tuple[int, Int[np.ndarray, "M 3"], int]],
    voxel_size: float,
    comments: Sequence[str] = (),
) -> bytes:
    """Binary little-endian PLY with x, y, z (float32, metres), red, green, blue (uint8), instance and label
    (int32) per point.

    Args:
        objects: (object number, voxel cells, label index or -1) per object; point = (cell + 0.5) * voxel_size.
        voxel_size: edge of a voxel cell, metres.
        comments: header comment lines (what the export holds, the label names).

    Shapes:
        objects[i][1]: (M_i, 3) int
    """
    numbers = [n for n, _, _ in objects]
    colours = instance_colours(max(numbers) + 1 if numbers else 0)
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("instance", "<i4"),
            ("label", "<i4"),
        ]
    )
    parts = []
    for number, cells, label in objects:
        cells = np.asarray(cells).reshape(-1, 3)
        arr = np.empty(len(cells), dtype=dtype)
        pts = (cells.astype(np.float64) + 0.5) * voxel_size
        arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        arr["red"], arr["green"], arr["blue"] = colours[number]
        arr["instance"] = number
        arr["label"] = label
        parts.append(arr)
    data = np.concatenate(parts) if parts else np.empty(0, dtype=dtype)
    lines = ["ssg map export: voxel centres coloured by instance", *comments]
    if any("\n" in c for c in lines):
        raise ValueError("a PLY comment cannot hold a line break")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        + "".join(f"comment {c}\n" for c in lines)
        + f"element vertex {len(data)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int instance\n"
        "property int label\nend_header\n"
    )
    return header.encode("ascii") + data.tobytes()


def map_ply(reader: MapReader, map_id: str, *, as_of: int | None = None, uncapped: bool = False) -> bytes:
    """The PLY export of a map now or as of a committed frame.

    Now and capped (the default), each object's voxels are its stored working state, thinned by the mapper to
    at most ``mapping.max_voxels`` cells. As of a frame, or ``uncapped``, they are the union of the voxels of
    every observation (segment) of the object and of the objects merged into it, up to that frame (the last
    one for ``uncapped`` now): the whole surface seen, not the mapper's sample of it.

    Raises:
        NotFound: no such map.
        InvalidInput: ``as_of`` is past the map's last committed frame.
    """
    spec = reader.get_map(map_id)
    frame = as_of if as_of is not None else (reader.last_frame(map_id) if uncapped else None)
    snaps = reader.objects_as_of(map_id, frame)
    voxels = (
        "stored object state (large objects thinned to mapping.max_voxels cells)"
        if frame is None
        else "union of the voxels of every observation (uncapped)"
    )
    about = reader.objects_by_ids(map_id, [s.id for s in snaps])
    best = {oid: o.about.labels[0] for oid, o in about.items() if o.about is not None and o.about.labels}
    names = sorted(set(best.values()))
    index = {name: k for k, name in enumerate(names)}
    comments = [
        f"map_id {map_id}",
        f"as_of {'now' if as_of is None else as_of}",
        f"voxels {voxels}",
        f'instance: the object number N of object id "{map_id}:O<N>"',
        "label: index K of a line 'label K NAME' below, the object's best label now (-1: none yet)",
        *(f"label {k} {name}" for k, name in enumerate(names)),
    ]
    objects = [(object_seq(s.id), s.voxels, index.get(best.get(s.id, ""), -1)) for s in snaps]
    return ply_bytes(objects, spec.voxel_size, comments)
