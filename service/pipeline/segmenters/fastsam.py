"""FastSAM (Zhao et al., 2023) through ultralytics: a YOLOv8-seg network that segments everything at once.

ultralytics is an optional extra (``pip install 'ssg-mapping[fastsam]'``); without it, building this
segmenter raises ``ModelUnavailable`` saying so. Checkpoints are ultralytics ``.pt`` files (FastSAM-s.pt,
FastSAM-x.pt, or any YOLO segmentation checkpoint) at a configured path; nothing is downloaded. The
checkpoint format of ultralytics is a pickled module, so only load checkpoints you trust.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from service.errors import ModelUnavailable
from service.pipeline.encoders.images import check_rgb, resolve_device
from service.pipeline.protocols import Masks
from service.records import Frame


class FastSamConfig(BaseModel):
    """FastSAM everything-mode segmentation (the paper's fast segmenter)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["fastsam"] = "fastsam"
    model_path: Path
    """An ultralytics checkpoint (.pt), e.g. FastSAM-s.pt."""
    imgsz: int = Field(default=1024, ge=32)
    """Network input size (longest side, multiple of 32), FastSAM's default 1024."""
    conf: float = Field(default=0.4, ge=0, le=1)
    """Confidence below which masks are dropped."""
    iou: float = Field(default=0.9, gt=0, le=1)
    """NMS IoU threshold of the detector."""
    max_det: int = Field(default=300, ge=1)
    """Masks per frame at most."""
    device: str = "auto"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``."""
    half: bool = False
    """float16 inference (CUDA only)."""

    def build(self) -> FastSamSegmenter:
        return FastSamSegmenter(self)


def _import_ultralytics() -> Any:
    try:
        import ultralytics
    except ImportError as exc:
        raise ModelUnavailable(
            "the fastsam segmenter needs ultralytics, an optional extra: pip install 'ssg-mapping[fastsam]' "
            "(or choose the sam or geometric segmenter)"
        ) from exc
    return ultralytics


def results_to_masks(result: Any, height: int, width: int) -> Masks:
    """Converts one ultralytics ``Results`` (masks, boxes with confidences) into ``Masks`` at frame size.

    Masks that come at the network's resolution (no ``retina_masks``) are resized to the frame.

    Shapes:
        -> masks (N, height, width), scores (N,)
    """
    import torch
    import torch.nn.functional as F

    if result.masks is None or result.boxes is None or len(result.boxes) == 0:
        return Masks(masks=np.zeros((0, height, width), bool), scores=np.zeros(0, np.float32))
    data = result.masks.data.float()
    if tuple(data.shape[-2:]) != (height, width):
        data = F.interpolate(data[:, None], size=(height, width), mode="bilinear", align_corners=False)[:, 0]
    masks = (data > 0.5).cpu().numpy()
    scores = torch.as_tensor(result.boxes.conf).float().clamp(0, 1).cpu().numpy().astype(np.float32)
    keep = masks.reshape(len(masks), -1).any(1)
    return Masks(masks=masks[keep], scores=scores[keep])


class FastSamSegmenter:
    """``Segmenter``: FastSAM masks for a frame, scored by the detector's confidence."""

    def __init__(self, config: FastSamConfig) -> None:
        ultralytics = _import_ultralytics()
        self.config = config
        self.device = resolve_device(config.device)
        path = Path(config.model_path).expanduser()
        if not path.is_file():
            raise ModelUnavailable(
                f"FastSAM checkpoint not found at {path}; set FastSamConfig.model_path to a .pt file"
            )
        try:
            # FastSAM's predictor adds its everything-mode post-processing to the YOLO-seg network.
            self._model = ultralytics.FastSAM(str(path))
        except Exception as exc:  # ultralytics raises a variety of types for a bad checkpoint
            raise ModelUnavailable(
                f"{path} is not a loadable ultralytics segmentation checkpoint: {exc}"
            ) from exc
        self._lock = threading.Lock()

    def segment(self, frame: Frame) -> Masks:
        """Everything-mode masks of the frame at its resolution.

        Shapes:
            frame.rgb: (H, W, 3) -> masks (N, H, W), scores (N,)
        """
        rgb = check_rgb(frame.rgb)
        cfg = self.config
        bgr = np.ascontiguousarray(rgb[:, :, ::-1])  # ultralytics reads numpy images as OpenCV BGR
        options: dict[str, Any] = {}
        if cfg.half and self.device.startswith("cuda"):
            options["half"] = True  # passed only when wanted: recent ultralytics warns about the argument
        with self._lock:
            results = self._model.predict(
                source=bgr,
                imgsz=cfg.imgsz,
                conf=cfg.conf,
                iou=cfg.iou,
                max_det=cfg.max_det,
                retina_masks=True,
                device=self.device,
                verbose=False,
                **options,
            )
        return results_to_masks(results[0], rgb.shape[0], rgb.shape[1])
