"""Every frame's predictions of a predicate model on generated sequences, recorded and compared: the check that
a change made for speed predicts the same, scores included, on every frame of the development scenes.

    python -m service.bench.predicate_frames record OUT.json [--seeds 11,13,17] [--presets oracle,offline]
        [--noise 1] [--model rules]
    python -m service.bench.predicate_frames compare BEFORE.json AFTER.json

Record once with the code before the change (a copy of its ``service`` first on ``PYTHONPATH``, with this file
copied into it where it predates it) and once after; ``compare`` prints, per sequence, the frames and the
predictions compared and the first differences, and exits with 1 on any. A frame is what the mapper handed
the model (``predict``'s output in its own order, before the mapper keeps the pairs it asked for), so equal
records mean that every frame's context was the same too: the mapper integrates each frame's predictions
into the next frame's input. The development seeds are the rules' (``service.bench.predicates``: never the
held-out ones); the sequences are perceived once and cached as ``ssg bench predicates`` caches them.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.mapping.config import GnnPredicateConfig, MappingConfig, PredicateConfig, RulesPredicateConfig
from service.records import LocalGraph, MapSpec

DEVELOPMENT_SEEDS: tuple[int, ...] = (11, 13, 17)
"""The scenes the rules' thresholds were chosen on (``service.bench.predicates.HELD_OUT_SEEDS`` are not)."""

Frame = dict[str, Any]
"""One ``predict`` call: ``frame`` (its index), ``pairs`` (how many), ``predicted`` ([subject, predicate, object,
score] rows in the model's order)."""


@dataclass
class _Recorder:
    """A predicate model wrapped to keep what each ``predict`` returned."""

    inner: Any
    frames: list[Frame] = field(default_factory=list)
    source: str = field(init=False)

    def __post_init__(self) -> None:
        self.source = str(self.inner.source)

    def predict(self, ctx):
        out = self.inner.predict(ctx)
        rows = [[p.subject, p.predicate, p.object, p.score] for p in out]
        self.frames.append({"frame": int(ctx.frame_idx), "pairs": len(ctx.pairs), "predicted": rows})
        return out


def record_sequence(graphs: Sequence[LocalGraph], spec: MapSpec, predicates: PredicateConfig) -> list[Frame]:
    """Map ``graphs`` with the model ``predicates`` (as ``ssg bench predicates`` maps them) and return every
    frame's predictions."""
    from service.mapping.mapper import Mapper
    from service.mapping.predicates import build_predicate_model

    cfg = MappingConfig(predicates=predicates)
    rec = _Recorder(build_predicate_model(cfg.predicates))
    mapper = Mapper(spec, cfg, predicate_model=rec)
    for g in graphs:
        mapper.integrate(g)
    return rec.frames


def record(
    seeds: Sequence[int],
    presets: Sequence[str],
    noise: Sequence[int],
    predicates: PredicateConfig,
    cache: Path,
    frames: int = 40,
    width: int = 320,
    height: int = 240,
) -> dict[str, list[Frame]]:
    """Every frame's predictions of each generated sequence, by ``<preset>/<seed>-n<noise>``."""
    from service.bench.scenes import SceneKey, perceived

    out: dict[str, list[Frame]] = {}
    for preset in presets:
        for nz in noise:
            for seed in seeds:
                graphs, spec, _ = perceived(SceneKey(seed, nz, frames, width, height), preset, cache)
                out[f"{preset}/{seed}-n{nz}"] = record_sequence(graphs, spec, predicates)
    return out


def compare(before: dict[str, list[Frame]], after: dict[str, list[Frame]], limit: int = 5) -> list[str]:
    """The differences between two records (at most ``limit`` per sequence); empty when they are identical."""
    diffs: list[str] = []
    for name in sorted(set(before) | set(after)):
        if name not in before or name not in after:
            diffs.append(f"{name}: only in {'the second' if name in after else 'the first'} record")
            continue
        a, b = before[name], after[name]
        found: list[str] = []
        if len(a) != len(b):
            found.append(f"{name}: {len(a)} frames against {len(b)}")
        for fa, fb in zip(a, b, strict=False):
            if fa != fb:
                found.append(f"{name}: frame {fa['frame']}: {_frame_diff(fa, fb)}")
        diffs += found[:limit]
    return diffs


def _frame_diff(a: Frame, b: Frame) -> str:
    if a["frame"] != b["frame"] or a["pairs"] != b["pairs"]:
        return f"frame {a['frame']} ({a['pairs']} pairs) against frame {b['frame']} ({b['pairs']} pairs)"
    ra, rb = [tuple(r) for r in a["predicted"]], [tuple(r) for r in b["predicted"]]
    only_a, only_b = sorted(set(ra) - set(rb)), sorted(set(rb) - set(ra))
    if not only_a and not only_b:
        return "the same predictions in another order"
    return f"{only_a[:3]} (first) against {only_b[:3]} (second)"


def summary(rec: dict[str, list[Frame]]) -> str:
    frames = sum(len(v) for v in rec.values())
    preds = sum(len(f["predicted"]) for v in rec.values() for f in v)
    pairs = sum(f["pairs"] for v in rec.values() for f in v)
    return f"{len(rec)} sequences, {frames} frames, {pairs} pairs, {preds} predictions"


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m service.bench.predicate_frames", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="record every frame's predictions")
    r.add_argument("out", type=Path)
    r.add_argument("--seeds", default=",".join(map(str, DEVELOPMENT_SEEDS)))
    r.add_argument("--presets", default="oracle,offline")
    r.add_argument("--noise", default="1")
    r.add_argument("--model", choices=("rules", "gnn"), default="rules")
    r.add_argument("--cache", type=Path, default=Path(".cache/scenes"))
    c = sub.add_parser("compare", help="compare two records")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "record":
        from service.mapping.predicates.gnn import default_checkpoint

        cfg: PredicateConfig = (
            RulesPredicateConfig()
            if args.model == "rules"
            else GnnPredicateConfig(checkpoint=default_checkpoint())
        )
        presets = [p.strip() for p in args.presets.split(",") if p.strip()]
        rec = record(_ints(args.seeds), presets, _ints(args.noise), cfg, args.cache)
        args.out.write_text(json.dumps(rec) + "\n")
        print(f"{args.out}: {summary(rec)}")
        return 0
    before, after = (json.loads(p.read_text()) for p in (args.before, args.after))
    diffs = compare(before, after)
    for d in diffs:
        print(d)
    print(f"{'DIFFERENT' if diffs else 'identical'}: {summary(before)} against {summary(after)}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
