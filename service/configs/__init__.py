"""An example worker config per preset (``<preset>.toml``), shipped with the package.

Each holds the preset's whole ``[pipeline]`` section and the ``[mapping]`` defaults, every key spelled out, so a
user copies one and changes what they need (``ssg map --config FILE``). They are written from the code by
``python -m service.configs`` (needs ``tomlkit``, a dev dependency), and a test checks they still match it.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from service.errors import InvalidInput

WHAT = {
    "offline": "geometric segmenter + EfficientNet-Lite0 + ConSE; CPU, weights shipped in PyPI packages",
    "mobilesam": "MobileSAM prompted by the geometric segmenter + the offline features; CPU (checkpoint from "
    "./ssg.sh setup)",
    "paper": "FastSAM-s + DINOv2 ViT-S/14 + MaskCLIP (CLIP ViT-B/16) on CUDA; set each model_path to your "
    "checkpoints",
    "oracle": "ground-truth masks of generated sequences (evaluates the mapping backend alone)",
}
"""One line per preset for the file's header."""


def example_path(preset: str) -> Path:
    """The shipped example config of ``preset``.

    Raises:
        InvalidInput: no such preset.
    """
    from service.pipeline.config import PRESETS

    if preset not in PRESETS:
        raise InvalidInput(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    return Path(str(files(__name__).joinpath(f"{preset}.toml")))


def render(preset: str) -> str:
    """The text of ``preset``'s example config, from ``service.pipeline.config.preset`` and
    ``service.mapping.config.preset_mapping``."""
    import tomlkit

    from service.mapping.config import preset_mapping
    from service.pipeline.config import preset as pipeline_preset

    doc = tomlkit.document()
    for line in (
        f"The {preset!r} preset: {WHAT[preset]}.",
        f"Run with: ssg map --source SOURCE --map-id ID --config {preset}.toml",
        "Every key is the preset's value; change what you need, delete the rest (defaults apply).",
        "What each key means: service/pipeline/config.py ([pipeline]), service/mapping/config.py ([mapping]).",
        "Written by `python -m service.configs` from the code.",
    ):
        doc.add(tomlkit.comment(line))
    doc.add(tomlkit.nl())
    doc["pipeline"] = pipeline_preset(preset).model_dump(mode="json", exclude_none=True)
    doc["mapping"] = preset_mapping(preset).model_dump(mode="json", exclude_none=True)
    return tomlkit.dumps(doc)
