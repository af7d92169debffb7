"""Configuration of the perception pipeline: one pydantic model, each pluggable stage chosen by ``type``.

``preset(name)`` gives the three shipped configurations; ``PipelineConfig.from_file`` reads YAML or JSON
(the same keys), e.g.::

    segmenter: {type: geometric, max_width: 320}
    dense: {type: efficientnet}
    semantic: {type: conse, top_k: 5}
    dbscan: {eps: 0.05, min_points: 10}
    voxel_size: 0.02
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.errors import InvalidInput
from service.pipeline.encoders import (
    ConSEConfig,
    DenseEncoderConfig,
    EfficientNetConfig,
    VisionLanguageConfig,
)
from service.pipeline.filters import FilterConfig
from service.pipeline.refine import RefineConfig
from service.pipeline.segmenters.fastsam import FastSamConfig
from service.pipeline.segmenters.geometric import GeometricConfig
from service.pipeline.segmenters.mobilesam import MobileSamConfig
from service.pipeline.segmenters.oracle import OracleConfig
from service.pipeline.segmenters.sam import SamConfig
from service.pipeline.static_map import StaticMapConfig
from service.pipeline.support_split import SupportSplitConfig
from service.pipeline.view_quality import ViewQualityConfig

SegmenterConfig = Annotated[
    GeometricConfig | OracleConfig | SamConfig | FastSamConfig | MobileSamConfig, Field(discriminator="type")
]
"""Which segmenter runs, by its ``type`` key."""

PresetName = Literal["offline", "mobilesam", "paper", "oracle"]
PAPER_MODELS: dict[str, str] = {
    "fastsam": "FastSAM-s.pt",
    "sam": "facebook/sam-vit-base",
    "dinov2": "facebook/dinov2-small",
    "maskclip": "openai/clip-vit-base-patch16",
}
"""Checkpoints the ``paper`` preset names: hub ids resolve in the local hugging face cache (nothing is
downloaded), ``FastSAM-s.pt`` relative to the working directory; override ``model_path`` keys to point
elsewhere (``ssg pipeline --config FILE``)."""
PRESETS: tuple[str, ...] = ("offline", "mobilesam", "paper", "oracle")
"""The shipped preset names (``preset(name)``); the worker and the CLI accept exactly these."""


class DbscanConfig(BaseModel):
    """The flying-pixel filter: DBSCAN per segment on pre-voxelized points, largest clusters kept."""

    model_config = ConfigDict(extra="forbid")

    eps: float = Field(default=0.05, gt=0)
    """Neighbourhood radius (metres)."""
    min_points: int = Field(default=5, ge=1)
    """Neighbours (the point included) that make a core point."""
    pre_voxel: float = Field(default=0.02, ge=0)
    """Points are first averaged per cell of this size (metres; 0: off), so that DBSCAN's cost and its
    density scale do not depend on the image resolution or the distance; keep it below ``eps``. At the
    default (the voxel size) DBSCAN runs on the voxelized cloud, i.e. voxelization comes before the
    flying-pixel filter instead of after it: a flying pixel is an isolated voxel either way, and the cost
    drops by the number of pixels per voxel."""
    keep_ratio: float = Field(default=0.3, gt=0, le=1)
    """Clusters at least this fraction of a segment's largest cluster are kept with it."""
    method: Literal["cells", "points"] = "cells"
    """``cells``: DBSCAN of the occupied cells of side ``eps`` weighted by their points, 26-neighbourhood
    (``dbscan.cell_dbscan``: never splits what point DBSCAN joins, ~7x cheaper than open3d's on a frame;
    points kept or dropped as by point DBSCAN on 99.5 % of the points of generated frames). ``points``:
    exact DBSCAN of the pre-voxelized points (``dbscan.dbscan``, sklearn's labels)."""
    neighbours: Literal["auto", "grid", "kdtree"] = "auto"
    """Radius-graph backend of ``points``: ``grid`` (torch, any device), ``kdtree`` (scipy, CPU), ``auto``
    (kdtree on CPU)."""
    device: str | None = None
    """``cpu``, ``cuda``…; unset: the pipeline's device."""


class PipelineConfig(BaseModel):
    """Everything that makes one perception pipeline."""

    model_config = ConfigDict(extra="forbid")

    segmenter: SegmenterConfig = Field(default_factory=GeometricConfig)
    dense: DenseEncoderConfig = Field(default_factory=EfficientNetConfig)
    semantic: VisionLanguageConfig = Field(default_factory=ConSEConfig)
    filters: FilterConfig = Field(default_factory=FilterConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    support_split: SupportSplitConfig = Field(default_factory=SupportSplitConfig)
    """Objects left inside the mask of the support they stand on get masks of their own (after refine)."""
    view: ViewQualityConfig = Field(default_factory=ViewQualityConfig)
    dbscan: DbscanConfig = Field(default_factory=DbscanConfig)
    voxel_size: float = Field(default=0.02, gt=0)
    """Voxel size of segments (metres): points are averaged per voxel, voxels are ``floor(p / voxel_size)``."""
    max_depth: float = Field(default=8.0, gt=0)
    """Depth beyond this (metres) is treated as no measurement."""
    min_voxels: int = Field(default=3, ge=1)
    """Segments with fewer occupied voxels after DBSCAN are dropped."""
    touch_padding: float = Field(default=0.1, ge=0)
    """Boxes padded by this (metres) that intersect make a candidate pair for predicates. The paper pads by
    5 cm (``service.records.TOUCH_PADDING``, touching objects only); 10 cm on each box reaches the 0.2 m surface
    gap of CLOSE_BY."""
    static_map: StaticMapConfig | None = None
    """Optional mesh of the building; depth on it is dropped before segmentation."""
    device: str = "cpu"
    """Device of the pipeline's own torch work (DBSCAN, voxelization)."""
    torch_threads: int = Field(default=1, ge=0)
    """torch CPU threads, set once when the pipeline is built (0: ``os.cpu_count()``). One by default: on a
    shared 2-core machine two OpenMP threads spin-wait for each other (EfficientNet 2.2 s instead of 0.2 s
    per frame measured here; ``OMP_WAIT_POLICY=PASSIVE`` recovers it but gains nothing); raise it on a
    machine with idle cores."""

    @classmethod
    def from_file(cls, path: str | Path) -> PipelineConfig:
        """Read a YAML (``.yaml``/``.yml``) or JSON file; unknown keys and ``type`` values are errors."""
        p = Path(path)
        if not p.is_file():
            raise InvalidInput(f"pipeline config {p} does not exist")
        text = p.read_text()
        try:
            if p.suffix.lower() in (".yaml", ".yml"):
                import yaml

                data: Any = yaml.safe_load(text)
            else:
                data = json.loads(text)
        except Exception as exc:
            raise InvalidInput(f"pipeline config {p} is not valid {p.suffix or 'JSON'}: {exc}") from exc
        if not isinstance(data, dict):
            raise InvalidInput(f"pipeline config {p} must be a mapping of keys, got {type(data).__name__}")
        return cls.parse(data, where=str(p))

    @classmethod
    def parse(cls, data: dict[str, Any], where: str = "pipeline config") -> PipelineConfig:
        """Validate a mapping, turning pydantic's error into ``InvalidInput``."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise InvalidInput(f"{where}: {exc}") from exc


PAPER_SEGMENTERS: tuple[str, ...] = ("fastsam", "sam", "mobilesam")
"""Segmenters the ``paper`` preset can run (``preset("paper", segmenter=...)``)."""


def mobilesam_segmenter(device: str = "cpu") -> MobileSamConfig:
    """The MobileSAM segmenter of the presets: on a CPU few prompts (the geometric components' boxes and
    points, down to 25 pixels: the small things a frame shows at a distance) at a 320 input; on CUDA SAM's
    32 x 32 point grid at 1024, the encoder in float16."""
    if device == "cpu":
        return MobileSamConfig(
            image_size=320, pred_iou_thresh=0.6, stability_score_thresh=0.8, proposal_min_pixels=25
        )
    return MobileSamConfig(image_size=1024, prompts="grid", points_per_side=32, device=device, half=True)


def preset(name: str, segmenter: str | None = None) -> PipelineConfig:
    """The shipped configurations.

    - ``offline``: geometric segmenter + EfficientNet-Lite0 + ConSE (shipped weights only, CPU);
    - ``mobilesam``: MobileSAM (the checkpoint set-up fetches) prompted by the geometric segmenter's
      components + the offline preset's EfficientNet-Lite0 + ConSE, on the CPU;
    - ``paper``: FastSAM-s (or ``segmenter`` ``sam``: SAM ViT-B, ``mobilesam``: MobileSAM with a point grid)
      + DINOv2 ViT-S/14 + MaskCLIP (CLIP ViT-B/16) on CUDA, checkpoints from ``PAPER_MODELS``;
    - ``oracle``: ground-truth masks + EfficientNet-Lite0 + ConSE (evaluates the mapping backend alone).

    Raises:
        InvalidInput: an unknown name, or a ``segmenter`` for a preset other than ``paper``.
    """
    if segmenter is not None and name != "paper":
        raise InvalidInput(f"only the paper preset takes a segmenter choice, not {name!r}")
    if name == "offline":
        return PipelineConfig()
    if name == "mobilesam":
        return PipelineConfig(segmenter=mobilesam_segmenter("cpu"))
    if name == "oracle":
        # Ground-truth masks never hold an object inside its support's mask: nothing to split.
        return PipelineConfig(segmenter=OracleConfig(), support_split=SupportSplitConfig(enabled=False))
    if name == "paper":
        seg = segmenter or "fastsam"
        if seg not in PAPER_SEGMENTERS:
            raise InvalidInput(
                f"unknown paper segmenter {seg!r}; expected one of {', '.join(PAPER_SEGMENTERS)}"
            )
        seg_config: dict[str, Any] = (
            mobilesam_segmenter("cuda").model_dump(mode="json")
            if seg == "mobilesam"
            else {"type": seg, "model_path": PAPER_MODELS[seg]}
        )
        return PipelineConfig.parse(
            {
                "segmenter": seg_config,
                "dense": {"type": "dinov2", "model_path": PAPER_MODELS["dinov2"]},
                "semantic": {"type": "maskclip", "model_path": PAPER_MODELS["maskclip"]},
                "device": "cuda",
            },
            where="paper preset",
        )
    raise InvalidInput(f"unknown pipeline preset {name!r}; expected one of {', '.join(PRESETS)}")
