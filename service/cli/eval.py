"""``ssg eval --map-id ID --gt DIR``: score a stored map against a generated sequence's ground truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer


def text_label_fn(encoder: Any):
    """Label function: each object takes the class name whose text embedding is nearest by cosine.

    Raises:
        InvalidInput: object embeddings and text embeddings differ in dimension.
    """
    import numpy as np

    from service.errors import InvalidInput

    def label(emb: np.ndarray, class_names: list[str]) -> np.ndarray:
        T = np.asarray(encoder.encode_text(list(class_names)), np.float64)
        if T.shape[1] != emb.shape[1]:
            raise InvalidInput(
                f"object embeddings are {emb.shape[1]}-d but the text encoder {getattr(encoder, 'name', '?')!r} "
                f"gives {T.shape[1]}-d; evaluate with the encoder the map was built with"
            )
        T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
        E = emb.astype(np.float64) / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        return np.argmax(E @ T.T, axis=1)

    return label


GT_FORMATS = ("sim", "scannet", "replica")
"""Ground truths ``ssg eval`` reads: a generated sequence, a ScanNet scan, Replica as ConceptGraphs scores it."""


def detect_gt_format(path: Path) -> str:
    """``scannet`` (an ``*.aggregation.json`` beside the mesh), ``replica`` (``saved-maps-gt/``), else ``sim``."""
    if path.is_dir() and any(path.glob("*.aggregation.json")):
        return "scannet"
    if (path / "saved-maps-gt").is_dir():
        return "replica"
    return "sim"


def run_eval(
    runtime: Any,
    map_id: str,
    gt_dir: Path,
    *,
    text_encoder: Any | None = None,
    semantic: bool = True,
    gt_format: str | None = None,
    classes: Path | None = None,
):
    """Load the map from the runtime's database and score it.

    Args:
        runtime: a ``service.runtime.Runtime`` (its database and text encoders are the configured ones).
        text_encoder: default: the runtime's text encoder of the map's encoder.
        gt_format: one of ``GT_FORMATS`` (default: ``detect_gt_format``).
        classes: Replica's class names, one per line in the ground truth's column order.

    Returns:
        ``service.eval.EvalReport``; for Replica a ``service.eval.SemanticMetrics`` (semantics only).

    Raises:
        InvalidInput: an unknown format, a Replica ground truth without ``classes``, or unreadable files.
    """
    from service.errors import InvalidInput
    from service.eval import datasets, evaluate_map
    from service.sources.sim import load_ground_truth

    fmt = gt_format or detect_gt_format(gt_dir)
    if fmt not in GT_FORMATS:
        raise InvalidInput(f"unknown ground-truth format {fmt!r}; expected one of {', '.join(GT_FORMATS)}")
    if fmt == "replica" and classes is None:
        raise InvalidInput(
            "a Replica ground truth needs --classes FILE: its class names, one per line, in the column order of "
            "pc_embeddings (ConceptGraphs' REPLICA_CLASSES)"
        )
    state = runtime.store().load_state(map_id)
    label_fn = None
    if semantic or fmt == "replica":
        if text_encoder is None:
            text_encoder = runtime.text_encoders.get(state.spec.encoder)
        label_fn = text_label_fn(text_encoder)
    if fmt == "replica":
        assert classes is not None
        gt_points = datasets.load_replica_ground_truth(gt_dir, datasets.read_class_names(classes))
        return datasets.semantic_on_points(state.objects, gt_points, state.spec.voxel_size, label_fn)
    gt = datasets.load_scannet_ground_truth(gt_dir) if fmt == "scannet" else load_ground_truth(gt_dir)
    return evaluate_map(state.objects, state.predicates, gt, state.spec.voxel_size, label_fn)


def print_report(report: Any) -> None:
    """Print an EvalReport grouped as instances (seen surface), voxel instances, semantic, predicates, then
    per-predicate recall and the predicate confusion.

    Shared by `ssg eval` and `ssg demo`.
    """
    d = report.as_dict()
    for group in ("instances", "voxel_instances", "semantic", "predicates"):
        values = d[group]
        typer.echo(f"{group}:")
        if values is None:
            typer.echo("  (not computed)")
            continue
        for k, v in values.items():
            typer.echo(f"  {k:<28s} {v:.4f}" if isinstance(v, float) else f"  {k:<28s} {v}")
    per = d["per_predicate"]
    if per:
        ks = sorted({k for row in per.values() for k in row if k.startswith("R@") and k != "R@all"})
        typer.echo("per predicate (recall among the k best predictions):")
        typer.echo("  " + f"{'predicate':<14s}{'n_gt':>6s}" + "".join(f"{k:>8s}" for k in ks))
        for name, row in per.items():
            typer.echo("  " + f"{name:<14s}{row['n_gt']:>6d}" + "".join(f"{float(row[k]):>8.3f}" for k in ks))
    conf = d["predicate_confusion"]
    if conf:
        typer.echo("predicate confusion (ground truth -> best prediction of the same pair):")
        for name, row in conf.items():
            cells = ", ".join(f"{k} {v}" for k, v in sorted(row.items(), key=lambda kv: (-kv[1], kv[0])))
            typer.echo(f"  {name:<14s} {cells}")


def eval_map(
    map_id: Annotated[str, typer.Option("--map-id", help="The map to score.")],
    gt: Annotated[
        Path,
        typer.Option(
            "--gt",
            help="Ground truth: a sequence written by `ssg sim`, a ScanNet scan directory (mesh, segs.json, "
            "aggregation.json), or a Replica-semantic sequence (saved-maps-gt/, traj_w_c.txt).",
        ),
    ],
    as_json: Annotated[
        bool, typer.Option("--json", help="One JSON object: instances, semantic, predicates.")
    ] = False,
    semantic: Annotated[
        bool, typer.Option("--semantic/--no-semantic", help="Score semantics (loads the map's text encoder).")
    ] = True,
    gt_format: Annotated[
        str | None, typer.Option("--gt-format", help="sim, scannet or replica (default: from the files).")
    ] = None,
    classes: Annotated[
        Path | None,
        typer.Option("--classes", help="Replica: class names, one per line, in pc_embeddings' column order."),
    ] = None,
) -> None:
    """Instance P/R/F1 at IoU 0.25 and 0.5, mAcc and F-mIoU, predicate recall@k of a stored map; against
    Replica (ConceptGraphs' protocol) mAcc and F-mIoU only."""
    from service.runtime import Runtime

    with Runtime.open() as runtime:
        report = run_eval(runtime, map_id, gt, semantic=semantic, gt_format=gt_format, classes=classes)
    if not hasattr(report, "instances"):
        d = {"semantic": report.as_dict()}
        if as_json:
            typer.echo(json.dumps(d))
            return
        typer.echo("semantic:")
        for k, v in d["semantic"].items():
            typer.echo(f"  {k:<28s} {v:.4f}" if isinstance(v, float) else f"  {k:<28s} {v}")
        return
    if as_json:
        typer.echo(json.dumps(report.as_dict()))
    else:
        print_report(report)
