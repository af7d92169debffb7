"""Stage 2 (dense features) and stage 3 (open-vocabulary features) of the perception pipeline.

Each encoder is chosen by the ``type`` key of its config (``DenseEncoderConfig``, ``VisionLanguageConfig``);
``build_encoders`` builds the pair so that models they have in common (EfficientNet-Lite0 for the offline
``efficientnet`` + ``conse`` pair) run once per frame. ``text_encoder_for`` gives the text encoder of a
map's embedding space without loading any vision model. Importing this package loads no model and no torch.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from service.errors import InvalidInput, ModelUnavailable
from service.pipeline.encoders.conse import CONSE_NAME, ConSEConfig, ConSEEncoder, SentenceTextEncoder
from service.pipeline.encoders.dinov2 import DinoV2Config, DinoV2Encoder
from service.pipeline.encoders.efficientnet import (
    EfficientNetBackbone,
    EfficientNetBackboneSpec,
    EfficientNetConfig,
    EfficientNetEncoder,
)
from service.pipeline.encoders.maskclip import CLIPTextEncoder, MaskCLIPConfig, MaskCLIPEncoder
from service.pipeline.encoders.pooling import pool_masks
from service.pipeline.protocols import DenseEncoder, TextEncoder, VisionLanguageEncoder

DenseEncoderConfig = Annotated[EfficientNetConfig | DinoV2Config, Field(discriminator="type")]
VisionLanguageConfig = Annotated[ConSEConfig | MaskCLIPConfig, Field(discriminator="type")]

__all__ = [
    "CONSE_NAME",
    "CLIPTextEncoder",
    "ConSEConfig",
    "ConSEEncoder",
    "DenseEncoderConfig",
    "DinoV2Config",
    "DinoV2Encoder",
    "EfficientNetBackbone",
    "EfficientNetBackboneSpec",
    "EfficientNetConfig",
    "EfficientNetEncoder",
    "MaskCLIPConfig",
    "MaskCLIPEncoder",
    "SentenceTextEncoder",
    "VisionLanguageConfig",
    "build_encoders",
    "pool_masks",
    "text_encoder_for",
]


def build_encoders(
    dense: EfficientNetConfig | DinoV2Config, semantic: ConSEConfig | MaskCLIPConfig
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

    ``conse-effnetlite0-minilm`` needs nothing (the sentence model ships in a package); option ``device``.
    ``maskclip-*`` needs option ``model_path``: the CLIP checkpoint the map was built with (the
    ``model_path`` of its ``MaskCLIPConfig``); option ``device``. No vision model is loaded for ConSE; for
    MaskCLIP the checkpoint is loaded whole but only its text tower runs.

    Raises:
        InvalidInput: an unknown encoder name or option.
        ModelUnavailable: the weights of that encoder cannot be loaded here (the message says what to set).
    """
    if name == CONSE_NAME:
        _check_options(name, options, {"device"})
        return SentenceTextEncoder(device=str(options.get("device", "cpu")))
    if name.startswith("maskclip-"):
        _check_options(name, options, {"device", "model_path"})
        model_path = options.get("model_path")
        if not model_path:
            raise ModelUnavailable(
                f"text queries on {name!r} need the CLIP checkpoint it was built with: pass model_path "
                "(the model_path of the map's MaskCLIPConfig)"
            )
        return CLIPTextEncoder.load(str(model_path), name=name, device=str(options.get("device", "cpu")))
    raise InvalidInput(f"unknown encoder {name!r}; expected {CONSE_NAME!r} or 'maskclip-<checkpoint>'")


def _check_options(name: str, options: dict[str, object], allowed: set[str]) -> None:
    unknown = set(options) - allowed
    if unknown:
        raise InvalidInput(
            f"unknown options for {name}: {sorted(unknown)}; expected: {', '.join(sorted(allowed))}"
        )
