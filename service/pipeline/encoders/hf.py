"""Loading transformers models from a configured local directory or the local hub cache, never the network."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from service.errors import ModelUnavailable


def load_pretrained(cls: Any, model_path: str | Path, what: str, setting: str) -> Any:
    """``cls.from_pretrained(model_path, local_files_only=True)``, with ``ModelUnavailable`` on any failure.

    Args:
        cls: A transformers class (``Dinov2Model``, ``CLIPModel``, ``AutoTokenizer``, ...).
        model_path: A directory written by ``save_pretrained`` or a hub id already in the local hub cache.
        what: What is loaded, for the message ("DINOv2", "the CLIP tokenizer").
        setting: The config field that points at the weights, for the message.
    """
    text = str(model_path)
    if not text:
        raise ModelUnavailable(
            f"{what}: no weights configured; set {setting} to a local checkpoint directory"
        )
    path = Path(text).expanduser()
    source = str(path) if path.exists() else text
    try:
        return cls.from_pretrained(source, local_files_only=True)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise ModelUnavailable(
            f"{what} could not be loaded from {text!r} (offline): {exc}. Set {setting} to a directory written "
            "by save_pretrained (or a hub id present in the local hugging face cache)"
        ) from exc
