"""Stage 2 (dense features) and stage 3 (open-vocabulary features) of the perception pipeline.

Each encoder is chosen by the ``type`` key of its config (``DenseEncoderConfig``, ``VisionLanguageConfig``);
``build_encoders`` builds the pair so that models they have in common (EfficientNet-Lite0 for the offline
``efficientnet`` + ``conse`` pair) run once per frame. ``text_encoder_for`` gives the text encoder of a
map's embedding space without loading any vision model. Importing this package loads no model and no torch.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from service.errors import InvalidInput
from service.pipeline.encoders.conse import CONSE_NAME, ConSEConfig, ConSEEncoder, SentenceTextEncoder
from service.pipeline.encoders.efficientnet import (
    EfficientNetBackbone,
    EfficientNetBackboneSpec,
    EfficientNetConfig,
    EfficientNetEncoder,
)
from service.pipeline.encoders.pooling import pool_masks
from service.pipeline.protocols import DenseEncoder, TextEncoder, VisionLanguageEncoder

DenseEncoderConfig = Annotated[EfficientNetConfig, Field(discriminator="type")]
VisionLanguageConfig = Annotated[ConSEConfig, Field(discriminator="type")]

__all__ = [
    "CONSE_NAME",
    "ConSEConfig",
    "ConSEEncoder",
    "DenseEncoderConfig",
    "EfficientNetBackbone",
    "EfficientNetBackboneSpec",
    "EfficientNetConfig",
    "EfficientNetEncoder",
    "SentenceTextEncoder",
    "VisionLanguageConfig",
    "build_encoders",
    "pool_masks",
    "text_encoder_for",
]


def build_encoders(
    dense: EfficientNetConfig, semantic: ConSEConfig
) -> tuple[DenseEncoder, VisionLanguageEncoder]:
    """Builds the dense and the vision-language encoder of a pipeline, sharing what they can.

    ``efficientnet`` with ``conse`` and equal backbone specs share one ``EfficientNetBackbone``: the first
    ``encode`` of a frame runs the network, the second reuses its result for the same image array.
    """
    if (
        isinstance(dense, EfficientNetConfig)
        and isinstance(semantic, ConSEConfig)
        and dense.backbone == semantic.backbone
    ):
        backbone = EfficientNetBackbone(dense.backbone)
        return dense.build(backbone=backbone), semantic.build(backbone=backbone)
    return dense.build(), semantic.build()


def text_encoder_for(name: str, **options: object) -> TextEncoder:
    """The text encoder of the embedding space called ``name`` (a map's ``encoder``).

    Options: ``device`` (ConSE's sentence model).

    Raises:
        InvalidInput: an unknown encoder name.
        ModelUnavailable: the weights of that encoder cannot be loaded here (the message says what to set).
    """
    if name == CONSE_NAME:
        unknown = set(options) - {"device"}
        if unknown:
            raise InvalidInput(f"unknown options for {CONSE_NAME}: {sorted(unknown)}; expected: device")
        return SentenceTextEncoder(device=str(options.get("device", "cpu")))
    raise InvalidInput(f"unknown encoder {name!r}; expected {CONSE_NAME!r}")
