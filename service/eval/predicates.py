"""Predicate recall in the 3DSSG protocol: triplet recall@k and per-edge predicate recall@k, with means."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

SYMMETRIC: frozenset[str] = frozenset({"TOUCHING", "CLOSE_BY"})
"""Predicates whose direction carries no meaning; both sides are brought to (min, max) order."""


@dataclass(frozen=True)
class PredicateMetrics:
    """``triplet_recall[k]``: share of ground-truth triplets among the k best-scored predictions;
    ``predicate_recall[k]``: share of ground-truth triplets whose predicate is among the k best of its
    object pair. ``mean_*``: the same, averaged over the predicates present in the ground truth."""

    triplet_recall: tuple[tuple[int, float], ...]
    mean_triplet_recall: tuple[tuple[int, float], ...]
    predicate_recall: tuple[tuple[int, float], ...]
    mean_predicate_recall: tuple[tuple[int, float], ...]
    per_predicate: tuple[tuple[str, float, int], ...]
    """(predicate, recall over all predictions, ground-truth count)."""
    n_gt: int
    n_pred: int
    per_predicate_at: tuple[tuple[int, tuple[tuple[str, float], ...]], ...] = ()
    """Per k of ``triplet_ks``: (predicate, recall among the k best predictions); mR@k is their mean."""
    confusion: tuple[tuple[str, tuple[tuple[str, int], ...]], ...] = ()
    """Per ground-truth predicate: what the best-scored prediction of the same object pair is, counted:
    a predicate name (same direction, or symmetric), ``NAME~reversed`` (subject and object swapped), or
    ``none`` (no prediction for the pair)."""

    def as_dict(self) -> dict[str, float | int]:
        out: dict[str, float | int] = {}
        for name, series in (
            ("R", self.triplet_recall),
            ("mR", self.mean_triplet_recall),
            ("predicate_R", self.predicate_recall),
            ("predicate_mR", self.mean_predicate_recall),
        ):
            for k, v in series:
                out[f"{name}@{k}"] = v
        out.update(n_gt=self.n_gt, n_pred=self.n_pred)
        return out

    def per_predicate_dict(self) -> dict[str, dict[str, float | int]]:
        """Per ground-truth predicate: its count, recall over all predictions and at each k."""
        out: dict[str, dict[str, float | int]] = {
            p: {"n_gt": n, "R@all": r} for p, r, n in self.per_predicate
        }
        for k, rows in self.per_predicate_at:
            for p, r in rows:
                out[p][f"R@{k}"] = r
        return out

    def confusion_dict(self) -> dict[str, dict[str, int]]:
        """``confusion`` as nested dicts (ground-truth predicate -> best prediction of its pair -> count)."""
        return {p: dict(row) for p, row in self.confusion}


def _canon(s: object, p: str, o: object) -> tuple[object, str, object]:
    if p in SYMMETRIC and str(o) < str(s):
        s, o = o, s
    return (s, p, o)


def predicate_recall(
    gt: Iterable[tuple[object, str, object]],
    pred: Iterable[tuple[object, str, object, float]],
    *,
    triplet_ks: Sequence[int] = (20, 50, 100),
    predicate_ks: Sequence[int] = (1, 3),
) -> PredicateMetrics:
    """Recall of ground-truth triplets by scored predicted triplets (ids already in the same space).

    Args:
        gt: (subject, predicate, object) triplets.
        pred: (subject, predicate, object, score); duplicates keep their best score.
        triplet_ks: k of triplet recall (ranking over all predictions of the scene).
        predicate_ks: k of predicate recall (ranking of the predicates of each object pair).
    """
    gt_set = {_canon(*t) for t in gt}
    best: dict[tuple[object, str, object], float] = {}
    for s, p, o, score in pred:
        key = _canon(s, p, o)
        best[key] = max(float(score), best.get(key, float("-inf")))
    ranked = sorted(best, key=lambda k: (-best[k], str(k)))
    by_pred: dict[str, list[tuple[object, str, object]]] = defaultdict(list)
    for t in gt_set:
        by_pred[t[1]].append(t)

    def recall_of(hits: set[tuple[object, str, object]]) -> tuple[float, float]:
        if not gt_set:
            return 0.0, 0.0
        r = len(hits & gt_set) / len(gt_set)
        m = sum(len(set(ts) & hits) / len(ts) for ts in by_pred.values()) / len(by_pred)
        return r, m

    tr, mtr, per_k = [], [], []
    for k in triplet_ks:
        top = set(ranked[:k])
        r, m = recall_of(top)
        tr.append((k, r))
        mtr.append((k, m))
        per_k.append((k, tuple((p, len(set(ts) & top) / len(ts)) for p, ts in sorted(by_pred.items()))))
    pr, mpr = [], []
    for k in predicate_ks:
        r, m = recall_of(_top_k_per_pair(best, k))
        pr.append((k, r))
        mpr.append((k, m))
    all_hits = set(best)
    per = tuple((p, len(set(ts) & all_hits) / len(ts), len(ts)) for p, ts in sorted(by_pred.items()))
    confusion = _confusion(gt_set, best)
    return PredicateMetrics(
        triplet_recall=tuple(tr),
        mean_triplet_recall=tuple(mtr),
        predicate_recall=tuple(pr),
        mean_predicate_recall=tuple(mpr),
        per_predicate=per,
        n_gt=len(gt_set),
        n_pred=len(best),
        per_predicate_at=tuple(per_k),
        confusion=confusion,
    )


def _top_k_per_pair(best: dict[tuple[object, str, object], float], k: int) -> set[tuple[object, str, object]]:
    """The ``k`` best-scored predicates of every object pair (pairs keyed in the predicate's own canonical
    order; a symmetric predicate is a candidate of the pair in both directions)."""
    per_pair: dict[tuple[object, object], list[tuple[float, str]]] = defaultdict(list)
    for (s, p, o), score in best.items():
        per_pair[(s, o)].append((score, p))
        if p in SYMMETRIC:
            per_pair[(o, s)].append((score, p))
    hits = set()
    for (s, o), items in per_pair.items():
        for _, p in sorted(items, key=lambda x: (-x[0], x[1]))[:k]:
            hits.add(_canon(s, p, o))
    return hits


def _confusion(
    gt_set: set[tuple[object, str, object]], best: dict[tuple[object, str, object], float]
) -> tuple[tuple[str, tuple[tuple[str, int], ...]], ...]:
    """Per ground-truth predicate: what the best prediction of each of its pairs was (``none``, a predicate,
    or ``P~reversed`` for an asymmetric one pointing the other way)."""
    top_of_pair: dict[frozenset[object], tuple[float, str, object, object]] = {}
    for (s, p, o), score in best.items():
        pair = frozenset((s, o))
        cand = (score, p, s, o)
        cur = top_of_pair.get(pair)
        if cur is None or (-cand[0], cand[1], str(cand[2])) < (-cur[0], cur[1], str(cur[2])):
            top_of_pair[pair] = cand
    confusion: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for s, p, o in sorted(gt_set, key=str):
        hit = top_of_pair.get(frozenset((s, o)))
        if hit is None:
            col = "none"
        else:
            _, hp, hs, _ho = hit
            col = hp if hp in SYMMETRIC or hs == s else f"{hp}~reversed"
        confusion[p][col] += 1
    return tuple((p, tuple(sorted(row.items()))) for p, row in sorted(confusion.items()))
