"""``ssg bench predicates``: rules and GNN side by side on held-out generated scenes (R@20, R@50 with its ceiling,
R@100, the per-pair R@1, mR@50)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def bench_predicates(
    seeds: Annotated[
        str, typer.Option("--seeds", help="Held-out scene seeds, comma-separated (default: 31, 37, 41).")
    ] = "",
    noise: Annotated[str, typer.Option("--noise", help="Noise levels, comma-separated.")] = "0,1",
    presets: Annotated[str, typer.Option("--presets", help="Perception presets, comma-separated.")] = (
        "oracle,offline"
    ),
    models: Annotated[
        str,
        typer.Option(
            "--models", help="Predicate models: rules, gnn (the packaged checkpoint), comma-separated."
        ),
    ] = "rules,gnn",
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="GNN checkpoint (default: the packaged one).")
    ] = None,
    frames: Annotated[int, typer.Option("--frames", min=2, help="Frames per generated sequence.")] = 40,
    width: Annotated[int, typer.Option("--width", help="Image width.")] = 320,
    height: Annotated[int, typer.Option("--height", help="Image height.")] = 240,
    cache: Annotated[
        Path, typer.Option("--cache", help="Where generated and perceived sequences are kept between runs.")
    ] = Path(".cache/scenes"),
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Write the figures to this JSON file.")
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override of each preset's mapping defaults, mapping.KEY=VALUE dotted "
            "(mapping.stage2.cannot_link=false); repeatable. The predicate model is --models'.",
        ),
    ] = None,
) -> None:
    """Predicate recall of each model on held-out scenes per preset and noise, and its latency per frame."""
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from service.bench.predicates import HELD_OUT_SEEDS, pool, run_scene
    from service.bench.queries import mapping_override
    from service.bench.report import print_table, write_json
    from service.bench.scenes import SceneKey, perceived

    sets = set_ or []
    mapping_override(sets)  # a bad assignment fails before any perception
    seed_list = _ints(seeds) or list(HELD_OUT_SEEDS)
    configs = _model_configs(models, checkpoint)
    rows, figures = [], []
    for preset in [p.strip() for p in presets.split(",") if p.strip()]:
        for nz in _ints(noise):
            scenes = [perceived(SceneKey(s, nz, frames, width, height), preset, cache) for s in seed_list]
            base = mapping_override(sets, preset)  # the preset's mapping defaults, --set over them
            for name, cfg in configs.items():
                res = [run_scene(g, spec, seq, cfg, base) for g, spec, seq in scenes]
                f = pool(res)
                f.update(preset=preset, noise=nz, model=name, seeds=seed_list, set=sets)
                figures.append(f)
                rows.append(_row(preset, nz, name, f))
    print_table(
        f"predicates on scenes {seed_list} ({frames} frames, {width}x{height}); "
        "per-predicate columns are recall@50",
        _headers(),
        rows,
    )
    write_json(json_path, "predicates", {"runs": figures})


def _headers() -> list[str]:
    """The table's columns, in ``_row``'s order."""
    return [
        "preset",
        "noise",
        "model",
        "n_gt",
        "R@20",
        "R@50",
        "R@50 max",
        "R@100",
        "pair R@1",
        "mR@50",
        *(_SHORT[p] for p in _PRED_COLS),
        "ms/frame",
        "edges/frame",
        "ms/50 edges",
        "cpu ms/frame",
        "cpu ms/50 edges",
    ]


def _model_configs(models: str, checkpoint: Path | None) -> dict[str, Any]:
    """``--models`` as predicate configs by name.

    Raises:
        typer.BadParameter: a model is neither rules nor gnn.
    """
    from service.mapping.config import GnnPredicateConfig, RulesPredicateConfig
    from service.mapping.predicates.gnn import default_checkpoint

    configs: dict[str, RulesPredicateConfig | GnnPredicateConfig] = {}
    for m in [x.strip() for x in models.split(",") if x.strip()]:
        if m == "rules":
            configs[m] = RulesPredicateConfig()
        elif m == "gnn":
            configs[m] = GnnPredicateConfig(checkpoint=checkpoint or default_checkpoint())
        else:
            raise typer.BadParameter(f"unknown model {m!r}; expected rules or gnn", param_hint="--models")
    return configs


def _row(preset: str, nz: int, name: str, f: dict[str, Any]) -> list[Any]:
    return [
        preset,
        nz,
        name,
        f["n_gt"],
        f["R@20"],
        f["R@50"],
        f["R@50_ceiling"],
        f["R@100"],
        f["pair_R@1"],
        f["mR@50"],
        *(f["per_predicate_R@50"].get(p, float("nan")) for p in _PRED_COLS),
        f["ms_per_frame_p50"],
        f["edges_per_frame_mean"],
        f["ms_per_50_edges_p50"],
        f["cpu_ms_per_frame_p50"],
        f["cpu_ms_per_50_edges_p50"],
    ]


_PRED_COLS = ("STANDING_ON", "LYING_ON", "INSIDE", "SUPPORTED_BY", "ATTACHED_TO", "TOUCHING", "CLOSE_BY")
_SHORT = {
    "STANDING_ON": "stand",
    "LYING_ON": "lie",
    "INSIDE": "inside",
    "SUPPORTED_BY": "supp",
    "ATTACHED_TO": "attach",
    "TOUCHING": "touch",
    "CLOSE_BY": "close",
}
