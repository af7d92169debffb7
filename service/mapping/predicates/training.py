"""Training data for the IPP network, built incrementally as the paper describes, and its training loop.

Data (``scene_frames``): a generated sequence's local graphs are integrated frame by frame by the mapper (with
the geometric rules as the predicate model, so the global layer carries realistic, imperfect predicates).
At every frame the network's input is recorded exactly as inference builds it (``gnn.encode_frame``): the
local graph, the global graph so far with its live predicates, and the local-global matches. When the
sequence ends, each map object is matched one to one to a ground-truth object (``service.eval``'s
matching, floor and walls included) and every recorded directed edge gets the ground-truth predicates of
its two objects' instances as a multi-hot target (all zero when the pair has none or an object is
unmatched: the network learns to say nothing there). Objects merged away later are followed to the
object that absorbed them.

Training (``train``): binary cross-entropy with a per-label positive weight (negatives / positives,
capped), Adam, batches of frames (``gnn.collate``), a fixed seed and one thread so the same data and seed
give the same checkpoint. Validation is on held-apart scenes, with the decision the model makes at
inference (one (direction, label) per pair above the threshold): per-label recall and their mean, and
the share of pairs whose decision is right.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from service.mapping.predicates.gnn import (
    SYMMETRIC_PREDICATES,
    FrameGraph,
    GnnArch,
    PredicateGNN,
    collate,
    encode_frame,
    forward_frame,
    intra_op_threads,
)
from service.records import PREDICATES, LocalGraph, MapSpec


class _Recorder:
    """A predicate model that records each frame's network input and answers with the wrapped model."""

    def __init__(self, inner: Any, dense_dim: int, label_vec: dict[str, Tensor], seed: int) -> None:
        self.inner = inner
        self.source = inner.source
        self.dense_dim, self.label_vec, self.seed = dense_dim, label_vec, seed
        self.frames: list[tuple[FrameGraph, list[tuple[str, str]]]] = []

    def predict(self, ctx):  # the PredicateModel protocol
        enc = encode_frame(ctx, self.dense_dim, self.label_vec, self.seed)
        if enc is not None:
            g, directed = enc
            self.frames.append((g, [(ctx.segment_objects[i], ctx.segment_objects[j]) for i, j in directed]))
        return self.inner.predict(ctx)


def label_vectors(glove_dir: Path | None = None) -> dict[str, Tensor]:
    """GloVe vectors of every predicate label, as the GNN embeds the global layer's edges."""
    from service.mapping.predicates.glove import label_embeddings

    v = label_embeddings(PREDICATES, glove_dir)
    return {p: torch.from_numpy(v[i]) for i, p in enumerate(PREDICATES)}


def scene_frames(
    graphs: Sequence[LocalGraph],
    spec: MapSpec,
    gt_dir: Path,
    label_vec: dict[str, Tensor],
    *,
    labels: tuple[str, ...] = PREDICATES,
    seed: int = 0,
) -> list[FrameGraph]:
    """The labelled training frames of one perceived sequence (module docstring)."""
    from service.bench.mapping import _Obj, history_voxels, merge_roots
    from service.eval.report import evaluate_map
    from service.mapping.config import MappingConfig
    from service.mapping.mapper import Mapper
    from service.mapping.predicates.rules import RulesPredicateModel
    from service.sources.sim import load_ground_truth

    dense_dim = int(spec.dense_dim)
    rec = _Recorder(RulesPredicateModel(), dense_dim, label_vec, seed)
    mapper = Mapper(spec, MappingConfig(), predicate_model=rec)
    deltas = [mapper.integrate(g) for g in graphs]
    root = merge_roots(deltas)
    state = mapper.state()
    vox = history_voxels(deltas, [o.id for o in state.objects])
    objs = [_Obj(o.id, vox[o.id], o.semantic) for o in state.objects]
    gt = load_ground_truth(gt_dir)
    to_gt = dict(evaluate_map(objs, (), gt, spec.voxel_size).object_to_gt)
    truth: set[tuple[int, str, int]] = set()
    for r in gt.relations:
        truth.add((r.subject_id, r.predicate, r.object_id))
        if r.predicate in SYMMETRIC_PREDICATES:
            truth.add((r.object_id, r.predicate, r.subject_id))
    out = []
    for g, directed in rec.frames:
        y = np.zeros((len(directed), len(labels)), np.float32)
        for k, (s, o) in enumerate(directed):
            gs, go = to_gt.get(root(s)), to_gt.get(root(o))
            if gs is None or go is None:
                continue
            for c, label in enumerate(labels):
                if (gs, label, go) in truth:
                    y[k, c] = 1.0
        out.append(replace(g, labels=torch.from_numpy(y)))
    return out


@dataclass(frozen=True)
class EpochRow:
    """One line of the per-epoch table."""

    epoch: int
    train_loss: float
    val_loss: float
    val_mean_recall: float
    val_pair_accuracy: float
    seconds: float


def _decisions(probs: np.ndarray, threshold: float) -> list[tuple[int, int] | None]:
    """Per unordered pair (directions k and k + n of a frame): the (direction, label) chosen, or None."""
    n = probs.shape[0] // 2
    out: list[tuple[int, int] | None] = []
    for m in range(n):
        both = np.stack([probs[m], probs[m + n]])
        d, c = np.unravel_index(int(np.argmax(both)), both.shape)
        out.append((int(d), int(c)) if both[d, c] >= threshold else None)
    return out


@torch.no_grad()
def evaluate(
    model: PredicateGNN, frames: Sequence[FrameGraph], threshold: float = 0.5
) -> tuple[float, float, float, dict[str, float]]:
    """Validation loss, mean per-label recall of the decisions, pair accuracy, per-label recall."""
    model.eval()
    labels = model.arch.predicates
    hit = np.zeros(len(labels))
    pos = np.zeros(len(labels))
    right = total = 0
    losses = []
    for g in frames:
        logits = forward_frame(model, g)
        assert g.labels is not None
        losses.append(float(torch.nn.functional.binary_cross_entropy_with_logits(logits, g.labels)))
        probs = torch.sigmoid(logits).numpy()
        y = g.labels.numpy()
        n = y.shape[0] // 2
        for m, dec in enumerate(_decisions(probs, threshold)):
            truth = {(d, c) for d in (0, 1) for c in np.flatnonzero(y[m + d * n])}
            for c in {c for _, c in truth}:
                pos[c] += 1
            if dec is not None and dec in truth:
                hit[dec[1]] += 1
            total += 1
            right += int((dec is None and not truth) or (dec is not None and dec in truth))
    present = pos > 0
    per = {labels[c]: float(hit[c] / pos[c]) for c in np.flatnonzero(present)}
    mean_recall = float(np.mean(list(per.values()))) if per else 0.0
    return (
        float(np.mean(losses)) if losses else 0.0,
        mean_recall,
        right / total if total else 0.0,
        per,
    )


def train(
    train_frames: Sequence[FrameGraph],
    val_frames: Sequence[FrameGraph],
    arch: GnnArch,
    *,
    epochs: int = 30,
    lr: float = 2e-3,
    batch_frames: int = 8,
    seed: int = 0,
    max_seconds: float | None = None,
    max_pos_weight: float = 20.0,
    on_epoch: Callable[[EpochRow], None] | None = None,
    on_batch: Callable[[], None] | None = None,
) -> tuple[PredicateGNN, list[EpochRow], dict[str, float]]:
    """Train a ``PredicateGNN`` (module docstring); returns the best model by validation mean recall, the
    per-epoch rows and the best epoch's per-label validation recall (training recall when ``val_frames``
    is empty)."""
    # One thread: 10x faster than two contending threads on the 2-core machines, and reproducible.
    with intra_op_threads(1):
        return _train(
            train_frames,
            val_frames,
            arch,
            epochs,
            lr,
            batch_frames,
            seed,
            max_seconds,
            max_pos_weight,
            on_epoch,
            on_batch,
        )


def _train(
    train_frames: Sequence[FrameGraph],
    val_frames: Sequence[FrameGraph],
    arch: GnnArch,
    epochs: int,
    lr: float,
    batch_frames: int,
    seed: int,
    max_seconds: float | None,
    max_pos_weight: float,
    on_epoch: Callable[[EpochRow], None] | None,
    on_batch: Callable[[], None] | None,
) -> tuple[PredicateGNN, list[EpochRow], dict[str, float]]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = PredicateGNN(arch)
    ys = torch.cat([f.labels for f in train_frames if f.labels is not None])
    n_pos = ys.sum(dim=0)
    pos_weight = ((ys.shape[0] - n_pos) / n_pos.clamp_min(1.0)).clamp(1.0, max_pos_weight)
    loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    rows: list[EpochRow] = []
    best_state, best_score, best_per = None, -1.0, {}
    t0 = time.perf_counter()
    for epoch in range(1, epochs + 1):
        model.train()
        order = rng.permutation(len(train_frames))
        total = 0.0
        for b in range(0, len(order), batch_frames):
            g = collate([train_frames[i] for i in order[b : b + batch_frames]])
            assert g.labels is not None
            opt.zero_grad()
            loss = loss_fn(forward_frame(model, g), g.labels)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(order[b : b + batch_frames])
            if on_batch is not None:
                on_batch()
        eval_on = val_frames if val_frames else train_frames
        v_loss, v_mr, v_acc, per = evaluate(model, eval_on)
        row = EpochRow(epoch, total / max(len(order), 1), v_loss, v_mr, v_acc, time.perf_counter() - t0)
        rows.append(row)
        if on_epoch is not None:
            on_epoch(row)
        if v_mr > best_score:
            best_score, best_per = v_mr, per
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return model, rows, best_per
