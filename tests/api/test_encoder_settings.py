"""The API's text encoders come from the settings: a MaskCLIP map's CLIP checkpoint path is configured once."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.config import ModelSettings
from service.errors import ModelUnavailable
from service.runtime import TextEncoders


def test_maskclip_text_encoder_needs_the_configured_checkpoint(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ModelUnavailable, match="model_path"):
        TextEncoders().get("maskclip-vitb16")
    seen: dict[str, object] = {}

    def fake(name: str, **options: object) -> object:
        seen.update(options, name=name)
        return object()

    monkeypatch.setattr("service.pipeline.encoders.text_encoder_for", fake)
    cache = TextEncoders(ModelSettings(clip_path=Path("/models/clip"), device="cpu"))
    first = cache.get("maskclip-vitb16")
    assert seen == {"name": "maskclip-vitb16", "model_path": "/models/clip", "device": "cpu"}
    assert cache.get("maskclip-vitb16") is first  # loaded once per process
