"""``ssg bench predicates``: predicate recall of the rules and the GNN on held-out generated scenes.

Each held-out sequence (seeds in ``HELD_OUT_SEEDS``: never used to choose a rule threshold or to train) is
generated at each noise level, perceived once per preset (``service.bench.scenes``), mapped with each
predicate model (the mapper as the worker runs it, frame by frame), and scored by ``service.eval`` as
``ssg eval`` scores a stored map (the history's voxels, the one-to-one matching, floor and walls counted).

Figures are pooled over the sequences of a (preset, noise, model): a triplet recall@k is the number of
ground-truth triplets among each sequence's k best predictions, summed, over the ground-truth count; the
per-predicate recall@50 pools the same way, and mR@50 is their mean over the predicates present. Latency
is the model's ``predict`` per frame, wall clock and process CPU time (what the frame costs on an
uncontended core: the benchmark machine is shared), with the frame's candidate edges (unordered pairs).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.mapping.config import MappingConfig, PredicateConfig
from service.records import LocalGraph, MapSpec

HELD_OUT_SEEDS: tuple[int, ...] = (31, 37, 41)
"""Benchmark scenes. The rules' defaults were chosen on seeds 11, 13 and 17; the GNN trains on 1000 and up."""
KS: tuple[int, ...] = (20, 50, 100)
"""Triplet recall@k over each sequence's ranked predictions. A sequence of n ground-truth triplets caps R@k at
min(k, n) / n (the held-out scenes hold 62 to 85), so the table also gives that ceiling for k = 50 and the
per-pair figure (``pair R@1``: SceneGraphFusion's predicate recall given the object pairs)."""


@dataclass
class _Timed:
    """A predicate model wrapped to time ``predict`` and count its pairs."""

    inner: Any
    ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    edges: list[int] = field(default_factory=list)
    source: str = field(init=False)

    def __post_init__(self) -> None:
        self.source = str(self.inner.source)

    def predict(self, ctx):
        t, c = time.perf_counter(), time.process_time()
        out = self.inner.predict(ctx)
        self.cpu_ms.append((time.process_time() - c) * 1e3)
        self.ms.append((time.perf_counter() - t) * 1e3)
        self.edges.append(len(ctx.pairs))
        return out


@dataclass(frozen=True)
class SceneResult:
    """One (sequence, preset, model): the evaluation's predicate figures and the model's timings."""

    n_gt: int
    hits: dict[int, int]
    per_predicate_hits: dict[str, int]
    per_predicate_gt: dict[str, int]
    confusion: dict[str, dict[str, int]]
    ms: list[float]
    edges: list[int]
    f1: float
    cpu_ms: list[float] = field(default_factory=list)
    """Process CPU time of each ``predict`` (empty: not measured; the wall clock stands in)."""
    pair_hits: int = 0
    """Ground-truth triplets whose predicate is the best-scored one of their object pair (predicate R@1)."""


def run_scene(
    graphs: Sequence[LocalGraph],
    spec: MapSpec,
    gt_dir: Path,
    predicates: PredicateConfig,
    base: MappingConfig | None = None,
) -> SceneResult:
    """Map ``graphs`` with the predicate model ``predicates`` and the rest of ``base`` (the preset's mapping
    defaults, ``preset_mapping``; ``MappingConfig()`` if None) and score the map's predicates."""
    from service.bench.mapping import _Obj, history_voxels
    from service.eval.report import evaluate_map
    from service.mapping.mapper import Mapper
    from service.mapping.predicates import build_predicate_model
    from service.sources.sim import load_ground_truth

    cfg = (base or MappingConfig()).model_copy(update={"predicates": predicates})
    timed = _Timed(build_predicate_model(cfg.predicates))
    mapper = Mapper(spec, cfg, predicate_model=timed)
    deltas = [mapper.integrate(g) for g in graphs]
    state = mapper.state()
    vox = history_voxels(deltas, [o.id for o in state.objects])
    objs = [_Obj(o.id, vox[o.id], o.semantic) for o in state.objects]
    rep = evaluate_map(objs, state.predicates, load_ground_truth(gt_dir), spec.voxel_size)
    pm = rep.predicates
    n = pm.n_gt
    hits = {k: round(r * n) for k, r in pm.triplet_recall if k in KS}
    pair_hits = round(dict(pm.predicate_recall).get(1, 0.0) * n)
    per = pm.per_predicate_dict()
    return SceneResult(
        n_gt=n,
        hits=hits,
        per_predicate_hits={p: round(float(row["R@50"]) * int(row["n_gt"])) for p, row in per.items()},
        per_predicate_gt={p: int(row["n_gt"]) for p, row in per.items()},
        confusion=pm.confusion_dict(),
        ms=timed.ms,
        edges=timed.edges,
        f1=float(rep.instances.as_dict()["f1@0.5"]),
        cpu_ms=timed.cpu_ms,
        pair_hits=pair_hits,
    )


def pool(results: Sequence[SceneResult]) -> dict[str, Any]:
    """Pooled figures of several sequences (module docstring)."""
    n = sum(r.n_gt for r in results)
    out: dict[str, Any] = {"sequences": len(results), "n_gt": n}
    for k in KS:
        out[f"R@{k}"] = sum(r.hits[k] for r in results) / n if n else 0.0
    out["R@50_ceiling"] = sum(min(50, r.n_gt) for r in results) / n if n else 0.0
    out["pair_R@1"] = sum(r.pair_hits for r in results) / n if n else 0.0
    hits: dict[str, int] = defaultdict(int)
    gts: dict[str, int] = defaultdict(int)
    conf: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for r in results:
        for p, c in r.per_predicate_gt.items():
            gts[p] += c
            hits[p] += r.per_predicate_hits[p]
        for p, row in r.confusion.items():
            for q, c in row.items():
                conf[p][q] += c
    per = {p: hits[p] / gts[p] for p in sorted(gts)}
    out["mR@50"] = float(np.mean(list(per.values()))) if per else 0.0
    out["per_predicate_R@50"] = per
    out["per_predicate_n_gt"] = dict(sorted(gts.items()))
    out["confusion"] = {p: dict(row) for p, row in sorted(conf.items())}
    ms = np.array([m for r in results for m in r.ms])
    edges = np.array([e for r in results for e in r.edges])
    out["frames_timed"] = len(ms)
    out["ms_per_frame_p50"] = float(np.percentile(ms, 50)) if len(ms) else 0.0
    out["ms_per_frame_p95"] = float(np.percentile(ms, 95)) if len(ms) else 0.0
    out["edges_per_frame_mean"] = float(edges.mean()) if len(edges) else 0.0
    # Frame time scaled to 50 candidate edges (the target's unit), from the frames' own ms per edge.
    busy = edges > 0
    out["ms_per_50_edges_p50"] = float(np.percentile(ms[busy] / edges[busy] * 50, 50)) if busy.any() else 0.0
    cpu = np.array([m for r in results for m in (r.cpu_ms or r.ms)])
    out["cpu_ms_per_frame_p50"] = float(np.percentile(cpu, 50)) if len(cpu) else 0.0
    out["cpu_ms_per_50_edges_p50"] = (
        float(np.percentile(cpu[busy] / edges[busy] * 50, 50)) if busy.any() else 0.0
    )
    out["instance_f1@0.5_mean"] = float(np.mean([r.f1 for r in results])) if results else 0.0
    return out
