"""Objects' best-view thumbnails: the frame region of an object's highest view-quality observation as a JPEG.

``BestViews`` remembers, per object, the view quality of the crop it has kept; each committed frame offers its
segments, and a segment whose ``view_score`` beats its object's becomes the new crop (``crop_jpeg``). The worker
stores what it returns with the objects (``MapStore.keep_thumbnails``), and starts from the stored scores, so a
resumed run keeps replacing crops only by better views.
"""

from __future__ import annotations

import cv2
import numpy as np
from jaxtyping import UInt8

from service.records import BestView, Frame, FrameDelta

MAX_BYTES = 16 * 1024
"""Largest thumbnail (bytes): a JPEG is re-encoded at lower quality, then a smaller size, until it fits."""
MAX_SIDE = 192
"""Longest side of a thumbnail (pixels)."""
PAD = 0.12
"""Context around the segment's pixel box, as a share of its size on each side."""


def crop_jpeg(
    rgb: UInt8[np.ndarray, "H W 3"], pixel_box: tuple[int, int, int, int], max_bytes: int = MAX_BYTES
) -> bytes:
    """The region ``pixel_box`` ([u_min, v_min, u_max, v_max], inclusive) of ``rgb`` with a margin, as a JPEG
    of at most ``max_bytes`` and ``MAX_SIDE`` pixels on its longest side.

    Raises:
        ValueError: an empty box, or one outside the image.
    """
    h, w = rgb.shape[:2]
    u0, v0, u1, v1 = (int(x) for x in pixel_box)
    if u1 < u0 or v1 < v0 or u1 < 0 or v1 < 0 or u0 >= w or v0 >= h:
        raise ValueError(f"pixel box {pixel_box} is empty or outside the {w}x{h} image")
    du, dv = round((u1 - u0 + 1) * PAD), round((v1 - v0 + 1) * PAD)
    crop = rgb[max(0, v0 - dv) : min(h, v1 + dv + 1), max(0, u0 - du) : min(w, u1 + du + 1)]
    scale = min(1.0, MAX_SIDE / max(crop.shape[:2]))
    bgr = cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2BGR)
    while True:
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        img = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA) if scale < 1.0 else bgr
        for quality in (85, 70, 55, 40):
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
            if ok and buf.size <= max_bytes:
                return buf.tobytes()
        scale *= 0.7


class BestViews:
    """Per object, the view quality of the kept crop; ``offer`` returns the crops a frame improves."""

    def __init__(self, scores: dict[str, float] | None = None) -> None:
        self.scores = dict(scores or {})

    def offer(self, frame: Frame, delta: FrameDelta) -> list[BestView]:
        """The best new view of each object of ``delta`` whose view quality beats its kept crop's."""
        best: dict[str, tuple[float, str, tuple[int, int, int, int]]] = {}
        for seg in delta.segments:
            kept = max(self.scores.get(seg.object_id, -1.0), best.get(seg.object_id, (-1.0, "", ()))[0])
            if seg.view_score > kept:
                best[seg.object_id] = (float(seg.view_score), seg.id, seg.pixel_box)
        out = []
        for oid, (score, seg_id, box) in best.items():
            try:
                jpeg = crop_jpeg(frame.rgb, box)
            except ValueError:
                continue
            out.append(BestView(oid, jpeg, score, delta.frame.frame_idx, seg_id))
            self.scores[oid] = score
        return out
