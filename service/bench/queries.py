"""``ssg bench queries``: plain text queries for hand-labelled real objects, per perception preset.

Each preset's pipeline maps the source once in process (the mapper with active refinement, no store, as
``ssg bench mapping --quality`` does); every label's query ranks the map's objects by cosine similarity of
their open-vocabulary embeddings (what the API's text query ranks by), and a label is found when an object
within its radius is among the top k (``service.eval.queries``). Prints per label the rank of the first hit
and the top scores, the objects in the map and frames/s; with ``--picture`` writes the top-k hits' crops
(each object's largest observation, framed green for a hit and red otherwise), one row per label; with
``--sheet`` every object's crop, most cells first, labelled with its observations and cells.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from service.bench.report import print_table, write_json
from service.errors import InvalidInput

_CROP = 96


def _check_labels(
    frames: list[Any], labels: list[Any], options: dict[str, object], tol: float = 0.01
) -> None:
    """Each label's stored centroid must come back from its box on this source (the right sequence)."""
    from service.eval.queries import centroid_under_box, colour_camera

    cam = colour_camera(options)
    for lab in labels:
        if not 0 <= lab.frame < len(frames):
            raise InvalidInput(f"label {lab.name!r} is on frame {lab.frame}; the source has {len(frames)}")
        c = centroid_under_box(frames[lab.frame], lab.box, cam)
        if np.linalg.norm(c - np.asarray(lab.centroid)) > tol:
            raise InvalidInput(
                f"label {lab.name!r}: its box gives centroid {np.round(c, 3).tolist()} on this source, the file "
                f"says {list(lab.centroid)}; the labels were drawn on another sequence"
            )


def mapping_override(assignments: list[str], preset: str | None = None) -> Any:
    """The bench's mapping config with ``mapping.dotted.key=value`` assignments applied
    (``mapping.stage2.min_near=0.9``), over the mapping defaults of ``preset`` (``preset_mapping``: what
    ``ssg map --preset`` maps with) and active refinement.

    Raises:
        InvalidInput: an assignment without the ``mapping.`` prefix or ``=``, an unknown key, a refused value.
    """
    from pydantic import ValidationError

    from service.bench.pipeline import assign
    from service.mapping.config import MappingConfig, preset_mapping

    bad = [a for a in assignments if not a.startswith("mapping.")]
    if bad:
        raise InvalidInput(f"--set {bad[0]!r}: a mapping assignment starts with 'mapping.'")
    data = assign(
        preset_mapping(preset).model_copy(update={"refinement": "active"}).model_dump(mode="json"),
        [a.removeprefix("mapping.") for a in assignments],
        "mapping",
    )
    try:
        return MappingConfig.model_validate(data)
    except ValidationError as exc:
        raise InvalidInput(f"--set {assignments}: the mapping config refuses it: {exc}") from exc


def configs(
    name: str, threads: int, up: tuple[float, float, float] | None, sets: list[str]
) -> tuple[Any, Any]:
    """The pipeline and mapping configs of preset ``name`` with ``--set`` assignments; ``up`` (the bench's
    ``--up``) is the support split's and the mapper's (its predicates), as ``ssg map`` gives both the source's,
    unless a ``--set`` names them."""
    from service.bench.pipeline import override
    from service.pipeline.config import preset

    cfg = override(preset(name), [a for a in sets if not a.startswith("mapping.")])
    cfg = cfg.model_copy(update={"torch_threads": threads})
    mapping = mapping_override([a for a in sets if a.startswith("mapping.")], name)
    if up is not None:
        if cfg.support_split.up is None:
            cfg = cfg.model_copy(update={"support_split": cfg.support_split.model_copy(update={"up": up})})
        if mapping.up is None:
            mapping = mapping.model_copy(update={"up": up})
    return cfg, mapping


def _map(
    frames: list[Any],
    name: str,
    threads: int,
    up: tuple[float, float, float] | None,
    assignments: list[str] | None = None,
) -> dict[str, Any]:
    from service.mapping.mapper import Mapper
    from service.pipeline.pipeline import Pipeline
    from service.records import MapSpec

    cfg, mapping = configs(name, threads, up, assignments or [])
    pipe = Pipeline.from_config(cfg)
    spec = MapSpec(
        f"bench-queries-{name}", pipe.encoder_name, pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size
    )
    mapper = Mapper(spec, mapping)
    deltas, backend_ms = [], []
    t0 = time.perf_counter()
    for fr in frames:
        g = pipe.process(fr)
        t1 = time.perf_counter()
        deltas.append(mapper.integrate(g))
        backend_ms.append((time.perf_counter() - t1) * 1000.0)
    wall = time.perf_counter() - t0
    return {
        "pipe": pipe,
        "state": mapper.state(),
        "deltas": deltas,
        "fps": len(frames) / wall,
        "backend_p50_ms": float(np.percentile(backend_ms, 50)),
        "backend_p95_ms": float(np.percentile(backend_ms, 95)),
    }


def _best_views(deltas: list[Any], alive: set[str]) -> dict[str, tuple[int, tuple[int, int, int, int]]]:
    """Each alive object's largest observation (most points): (frame index, pixel box)."""
    from service.bench.mapping import merge_roots

    root = merge_roots(deltas)
    best: dict[str, tuple[int, int, tuple[int, int, int, int]]] = {}
    for d in deltas:
        for s in d.segments:
            r = root(s.object_id)
            if r in alive and (r not in best or s.n_points > best[r][0]):
                best[r] = (s.n_points, d.frame.frame_idx, s.pixel_box)
    return {o: (f, box) for o, (_, f, box) in best.items()}


def _crop(
    frames_by_idx: dict[int, Any], view: tuple[int, tuple[int, int, int, int]] | None, hit: bool
) -> np.ndarray:
    import cv2

    tile = np.zeros((_CROP, _CROP, 3), np.uint8)
    if view is not None and view[0] in frames_by_idx:
        u0, v0, u1, v1 = view[1]
        rgb = frames_by_idx[view[0]].rgb
        crop = rgb[max(v0, 0) : v1 + 1, max(u0, 0) : u1 + 1]
        if crop.size:
            s = (_CROP - 8) / max(crop.shape[:2])
            crop = cv2.resize(crop, (max(1, int(crop.shape[1] * s)), max(1, int(crop.shape[0] * s))))
            y, x = (_CROP - crop.shape[0]) // 2, (_CROP - crop.shape[1]) // 2
            tile[y : y + crop.shape[0], x : x + crop.shape[1]] = crop
    colour = (0, 200, 0) if hit else (220, 0, 0)
    cv2.rectangle(tile, (0, 0), (_CROP - 1, _CROP - 1), colour, 3)
    return tile


def _picture(
    path: Path, labels: list[Any], runs: dict[str, dict[str, Any]], frames: list[Any], k: int
) -> None:
    import cv2

    by_idx = {fr.frame_idx: fr for fr in frames}
    head_w = 150
    rows = []
    for j, lab in enumerate(labels):
        row = [np.full((_CROP, head_w, 3), 255, np.uint8)]
        cv2.putText(row[0], lab.name, (4, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.putText(row[0], f'"{lab.query}"', (4, 55), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 160), 1)
        for name, run in runs.items():
            res = run["results"][j]
            row.append(np.full((_CROP, 70, 3), 235, np.uint8))
            cv2.putText(row[-1], name[:9], (3, 50), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
            cents = {o.id: o.centroid for o in run["state"].objects}
            for oid in res.top_ids[:k]:
                hit = float(np.linalg.norm(cents[oid] - np.asarray(lab.centroid))) <= lab.radius
                row.append(_crop(by_idx, run["views"].get(oid), hit))
            row += [np.zeros((_CROP, _CROP, 3), np.uint8)] * (k - len(res.top_ids[:k]))
        rows.append(np.concatenate(row, axis=1))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))


def observation_counts(objects: list[Any]) -> dict[str, int]:
    """How many of the map's objects were observed once, twice, 3-5 and 6 or more times (``n_obs``)."""
    n = np.array([o.n_obs for o in objects], np.int64)
    return {
        "1": int((n == 1).sum()),
        "2": int((n == 2).sum()),
        "3-5": int(((n >= 3) & (n <= 5)).sum()),
        "6+": int((n >= 6).sum()),
    }


def object_sheet(
    path: Path, objects: list[Any], views: dict[str, Any], frames: list[Any], per_row: int = 12
) -> None:
    """Every object's crop (its largest observation), most cells first, each tile labelled with the object's
    number, observations and cells (``O12 n5 340``): what the map holds, to look at."""
    import cv2

    by_idx = {fr.frame_idx: fr for fr in frames}
    tiles = []
    for o in sorted(objects, key=lambda o: (-len(o.voxels), o.id)):
        tile = _crop(by_idx, views.get(o.id), False).copy()
        name = o.id.rsplit(":", 1)[-1]
        cv2.putText(
            tile,
            f"{name} n{o.n_obs} {len(o.voxels)}",
            (3, 12),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.33,
            (255, 255, 0),
            1,
        )
        tiles.append(tile)
    if not tiles:
        tiles.append(np.zeros((_CROP, _CROP, 3), np.uint8))
    tiles += [np.zeros((_CROP, _CROP, 3), np.uint8)] * (-len(tiles) % per_row)
    rows = [np.concatenate(tiles[i : i + per_row], axis=1) for i in range(0, len(tiles), per_row)]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))


def sheet_path(path: Path, preset: str) -> Path:
    """The sheet of one preset: ``kitchen.png`` -> ``kitchen_mobilesam.png``."""
    return path.with_name(f"{path.stem}_{preset}{path.suffix or '.png'}")


def main(
    source: str,
    labels_path: Path,
    presets: list[str],
    *,
    k: int = 3,
    threads: int = 1,
    up: tuple[float, float, float] | None = None,
    json_path: Path | None = None,
    picture: Path | None = None,
    assignments: list[str] | None = None,
    source_options: dict[str, object] | None = None,
    sheet: Path | None = None,
) -> dict[str, Any]:
    import torch

    from service.eval.queries import label_source_options, load_labels, rank_queries
    from service.sources import open_source

    torch.set_num_threads(threads or 1)
    _, labels = load_labels(labels_path)
    # The labels' own source options (the colour camera of an unregistered sequence), then the caller's: the
    # reader's own options (open_source checks their types and names).
    opts: dict[str, Any] = {**label_source_options(labels_path), **(source_options or {})}
    frames = list(open_source(source, **opts))
    _check_labels(frames, labels, opts)
    figures: dict[str, Any] = {
        "source": source,
        "labels": str(labels_path),
        "k": k,
        "frames": len(frames),
        "up": list(up) if up else None,
        "set": assignments or [],
        "source_options": {k: list(v) if isinstance(v, tuple) else v for k, v in opts.items()},
    }
    runs: dict[str, dict[str, Any]] = {}
    rows = []
    for name in presets:
        run = _map(frames, name, threads, up, assignments)
        objs = run["state"].objects
        text = run["pipe"].text_encoder().encode_text([lab.query for lab in labels])
        results = rank_queries(
            [o.id for o in objs],
            np.stack([o.centroid for o in objs]) if objs else np.zeros((0, 3)),
            np.stack([o.semantic for o in objs]) if objs else np.zeros((0, text.shape[1])),
            text,
            labels,
            k=k,
        )
        run["results"] = results
        run["views"] = _best_views(run["deltas"], {o.id for o in objs})
        runs[name] = run
        found = sum(1 for r in results if r.rank is not None and r.rank <= k)
        figures[name] = _preset_figures(run, len(objs), found, len(labels))
        rows += table_rows(name, run, figures[name], k)
        if sheet is not None:
            object_sheet(sheet_path(sheet, name), list(objs), run["views"], frames)
            print(f"every object's crop ({name}) written to {sheet_path(sheet, name)}")
    print_table(
        f"text queries for {len(labels)} labelled objects (hit: an object centroid within the label's radius)",
        ["preset", "label", "query", "rank of first hit", "nearest object m", f"top-{k} scores"],
        rows,
    )
    if picture is not None:
        _picture(picture, labels, runs, frames, k)
        print(f"top-{k} crops written to {picture}")
    write_json(json_path, "queries", figures)
    return figures


def table_rows(name: str, run: dict[str, Any], fig: dict[str, Any], k: int) -> list[list[Any]]:
    """One preset's rows of the printed table: each label's rank and scores, then the map's totals."""
    rows: list[list[Any]] = []
    for r in run["results"]:
        rows.append([name, r.name, r.query, r.rank if r.rank is not None else "-", f"{r.nearest_m:.2f}",
                     " ".join(f"{s:.2f}" for s in r.top_scores)])  # fmt: skip
    seen = " / ".join(str(v) for v in fig["observations"].values())
    retired = "{pruned} / {spurious}".format(**fig["retired"])
    for what, value in [
        (f"top-{k} found", f"{fig['found_top_k']}/{fig['labels']}"),
        ("objects in the map", fig["objects"]),
        ("objects pruned / spurious", retired),
        ("objects seen 1 / 2 / 3-5 / 6+ times", seen),
        ("frames/s", f"{run['fps']:.2f}"),
    ]:
        rows.append([name, "(all)", what, value, "", ""])
    return rows


def _retired(run: dict[str, Any]) -> dict[str, int]:
    """Objects the run's mapper retired, by reason (``records.RETIRED_REASONS``)."""
    from service.records import RETIRED_REASONS

    out = dict.fromkeys(RETIRED_REASONS, 0)
    for d in run["deltas"]:
        for o in d.objects:
            if o.retired_reason is not None:
                out[o.retired_reason] += 1
    return out


def _preset_figures(run: dict[str, Any], n_objects: int, found: int, n_labels: int) -> dict[str, Any]:
    """The JSON figures of one preset's run: counts, speed and every query's rank."""
    return {
        "objects": n_objects,
        "observations": observation_counts(list(run["state"].objects)),
        "retired": _retired(run),
        "found_top_k": found,
        "labels": n_labels,
        "fps": run["fps"],
        "backend_p50_ms": run["backend_p50_ms"],
        "backend_p95_ms": run["backend_p95_ms"],
        "queries": [
            {
                "name": r.name,
                "query": r.query,
                "rank": r.rank,
                "top_scores": list(r.top_scores),
                "nearest_object_m": r.nearest_m,
            }
            for r in run["results"]
        ],
    }
