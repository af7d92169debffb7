"""A bounded cache of evicted objects, kept decoded: read back without the store while they fit.

``EvictionConfig.cache_mib`` keeps the working state (``objects.Obj``) of the most recently evicted objects in
memory, up to that many MiB, with the live predicates that left memory with them; an object read back from the
cache is the very state that left memory, so the map is the one the store's read-back (and a mapper holding
everything) makes. It is exact without a version check because an evicted object does not change until it is
read back: only the mapper writes its map (under the lease), and it writes only objects in memory; an object is
evicted at least one frame after its last change, which that frame committed. The least recently evicted
entries leave first; one that left is read from the store, as without a cache.

Predicates: the read-back gives an object's live predicates whose other end is evicted or read with it. An entry
holds each live predicate that left memory while the entry's object was evicted (when it or its other end left):
while both ends are out nothing can change it (a frame touches only objects in memory, and the predicate stage
reads back the evicted ends of the predicates it looks at), and one whose other end has since been retired is
dropped by the read-back's filter, as the store leaves it out.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence

import numpy as np

from service.ids import object_seq
from service.mapping.objects import Obj
from service.records import Predicate

Key = tuple[str, str, str]

_OVERHEAD = 1200
"""Bytes of an entry beyond its arrays' buffers (the object, its array headers, the dictionaries' slots)."""


def obj_bytes(o: Obj) -> int:
    """Memory an object's working state holds: its arrays' buffers and a fixed overhead."""
    n = _OVERHEAD
    for a in (o.keys, o.blocks, o.dense, o.semantic, o.centroid, o.bmin, o.bmax, o.descriptor):
        n += a.nbytes
    for a in o.pending or ():
        n += a.nbytes
    if o.vox is not None:
        n += o.vox.nbytes
    return n


class EvictedCache:
    """Evicted objects by sequence number, least recently evicted first, within ``budget`` bytes.

    Args:
        budget: bytes the entries may hold (``obj_bytes`` each, plus 200 a predicate).
    """

    def __init__(self, budget: int) -> None:
        self.budget = int(budget)
        self._objs: OrderedDict[int, Obj] = OrderedDict()
        self._preds: dict[int, dict[Key, Predicate]] = {}
        self._size: dict[int, int] = {}
        self.bytes = 0
        self.hits = 0
        """Objects read back from the cache."""
        self.misses = 0
        """Objects read back from the store."""

    def __len__(self) -> int:
        return len(self._objs)

    def __contains__(self, seq: int) -> bool:
        return seq in self._objs

    def put(self, objs: Sequence[Obj], left: Iterable[Predicate]) -> None:
        """Objects leaving memory, and the live predicates leaving memory with them (each held by the entries
        of both its ends that are cached); then the oldest entries leave until the budget holds."""
        for o in objs:
            self._drop(o.seq)
            size = obj_bytes(o)
            self._objs[o.seq], self._preds[o.seq], self._size[o.seq] = o, {}, size
            self.bytes += size
        for p in left:
            for oid in (p.subject, p.object):
                held = self._preds.get(object_seq(oid))
                if held is not None:
                    held[(p.subject, p.predicate, p.object)] = p
                    self._size[object_seq(oid)] += 200
                    self.bytes += 200
        while self.bytes > self.budget and self._objs:
            self._drop(next(iter(self._objs)))

    def get(self, seqs: np.ndarray) -> tuple[list[Obj], list[Predicate], np.ndarray]:
        """Of these evicted objects (sorted sequence numbers): those cached, the predicates their entries hold,
        and the sequence numbers of the others (to read from the store). Changes nothing (a read ahead may call
        it on its own thread): ``take`` drops the entries once the objects are back."""
        hit = [s for s in seqs.tolist() if s in self._objs]
        if not hit:
            return [], [], seqs
        objs = [self._objs[s] for s in hit]
        preds = [p for s in hit for p in self._preds[s].values()]
        miss = np.setdiff1d(seqs, np.asarray(hit, dtype=seqs.dtype), assume_unique=True)
        return objs, preds, miss

    def take(self, seqs: Iterable[int], hits: int) -> None:
        """These objects are back in memory (``hits`` of them from the cache): their entries leave."""
        n = 0
        for s in seqs:
            n += 1
            self._drop(s)
        self.hits += hits
        self.misses += n - hits

    def _drop(self, seq: int) -> None:
        if self._objs.pop(seq, None) is not None:
            del self._preds[seq]
            self.bytes -= self._size.pop(seq)
