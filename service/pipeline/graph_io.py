"""Local graphs on disk, for inspection: one ``.npz`` per frame (no pickles), with a versioned header.

Layout: ``header`` (a JSON string: format, version, frame index, timestamp, size, voxel size, encoder,
timings), ``T_world_cam``, ``K``, ``touching``, and per-segment arrays concatenated over segments with
``point_offsets`` / ``voxel_offsets`` (S + 1 entries) delimiting each segment's rows; masks are bit-packed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from service.errors import InvalidInput
from service.records import LocalGraph, LocalSegment

FORMAT = "ssg-local-graph"
VERSION = 2


def save_local_graph(path: str | Path, graph: LocalGraph, *, voxel_size: float, encoder: str) -> Path:
    """Write ``graph`` to ``path`` (``.npz``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    segs = graph.segments
    header = {
        "format": FORMAT,
        "version": VERSION,
        "frame_idx": graph.frame_idx,
        "timestamp": graph.timestamp,
        "width": graph.width,
        "height": graph.height,
        "voxel_size": voxel_size,
        "encoder": encoder,
        "n_segments": len(segs),
        "timings_ms": [[k, v] for k, v in graph.timings_ms],
    }

    def offsets(arrs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([[0], np.cumsum([len(a) for a in arrs])]).astype(np.int64)

    masks = np.stack([s.mask for s in segs]) if segs else np.zeros((0, graph.height, graph.width), bool)
    arrays: dict[str, Any] = {
        "header": np.array(json.dumps(header)),
        "T_world_cam": np.asarray(graph.T_world_cam, np.float64),
        "K": np.asarray(graph.K, np.float64),
        "touching": np.asarray(graph.touching, np.int64).reshape(-1, 2),
        "masks_packed": np.packbits(masks.reshape(len(segs), -1), axis=1),
        "pixel_boxes": np.array([s.pixel_box for s in segs], np.int64).reshape(-1, 4),
        "points": np.concatenate([s.points for s in segs]) if segs else np.zeros((0, 3), np.float32),
        "point_offsets": offsets([s.points for s in segs]),
        "voxels": np.concatenate([s.voxels for s in segs]) if segs else np.zeros((0, 3), np.int32),
        "voxel_offsets": offsets([s.voxels for s in segs]),
        "centroids": np.array([s.centroid for s in segs], np.float32).reshape(-1, 3),
        "bbox_min": np.array([s.bbox_min for s in segs], np.float32).reshape(-1, 3),
        "bbox_max": np.array([s.bbox_max for s in segs], np.float32).reshape(-1, 3),
        "descriptors": np.array([s.descriptor for s in segs], np.float32).reshape(-1, 11),
        "dense": np.array([s.dense for s in segs], np.float32).reshape(len(segs), -1),
        "semantic": np.array([s.semantic for s in segs], np.float32).reshape(len(segs), -1),
        "view_scores": np.array([s.view_score for s in segs], np.float32),
        "n_pixels": np.array([s.n_pixels for s in segs], np.int64),
        "confidences": np.array([s.confidence for s in segs], np.float32),
    }
    np.savez_compressed(p, **arrays)
    return p


def load_local_graph(path: str | Path) -> tuple[LocalGraph, dict[str, object]]:
    """Read a file written by ``save_local_graph``: (graph, header)."""
    p = Path(path)
    if not p.is_file():
        raise InvalidInput(f"{p} does not exist")
    with np.load(p, allow_pickle=False) as z:
        try:
            header = json.loads(str(z["header"]))
        except (KeyError, ValueError) as exc:
            raise InvalidInput(f"{p}: not a local graph file (no readable header)") from exc
        if header.get("format") != FORMAT or header.get("version") != VERSION:
            raise InvalidInput(
                f"{p}: format {header.get('format')} v{header.get('version')}, expected {FORMAT} v{VERSION}"
            )
        n, h, w = int(header["n_segments"]), int(header["height"]), int(header["width"])
        masks = np.unpackbits(z["masks_packed"], axis=1, count=h * w).reshape(n, h, w).astype(bool)
        po, vo = z["point_offsets"], z["voxel_offsets"]
        segs = tuple(
            LocalSegment(
                mask=masks[i],
                pixel_box=tuple(int(x) for x in z["pixel_boxes"][i]),  # type: ignore[arg-type]
                points=z["points"][po[i] : po[i + 1]],
                voxels=z["voxels"][vo[i] : vo[i + 1]],
                centroid=z["centroids"][i],
                bbox_min=z["bbox_min"][i],
                bbox_max=z["bbox_max"][i],
                descriptor=z["descriptors"][i],
                dense=z["dense"][i],
                semantic=z["semantic"][i],
                view_score=float(z["view_scores"][i]),
                n_pixels=int(z["n_pixels"][i]),
                confidence=float(z["confidences"][i]),
            )
            for i in range(n)
        )
        graph = LocalGraph(
            frame_idx=int(header["frame_idx"]),
            timestamp=float(header["timestamp"]),
            T_world_cam=z["T_world_cam"],
            K=z["K"],
            width=w,
            height=h,
            segments=segs,
            touching=z["touching"],
            timings_ms=tuple((str(k), float(v)) for k, v in header["timings_ms"]),
        )
    return graph, header
