"""``python -m service.configs``: write the example config of every preset into this package."""

from __future__ import annotations

from service.configs import example_path, render
from service.pipeline.config import PRESETS

for name in PRESETS:
    path = example_path(name)
    path.write_text(render(name), encoding="utf-8")
    print(path)
