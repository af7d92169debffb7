"""Text-query embeddings: an LRU cache keyed by (encoder, text) in front of one batching thread per encoder.

A query's embedding is a pure function of the encoder and the text, and clients repeat their texts (the
console's heat map, an agent's loop, a dashboard's fixed queries): a cached embedding costs nothing, where
all-MiniLM-L6-v2 on a CPU costs about 14 ms. A miss goes to the encoder's own thread, which encodes every text
waiting at that moment in one batch: concurrent queries share a forward pass instead of queueing one by one on
the encoder (sentence-transformers' tokenizer is not thread-safe, so the encoders hold a lock), and no request
handler or event loop runs the model itself.
"""

from __future__ import annotations

import queue
import threading
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future

import numpy as np
from jaxtyping import Float

from service.pipeline.protocols import TextEncoder

DEFAULT_CACHE_SIZE = 4096
"""Texts kept per process: 6 MiB of 384-d float32 rows."""
MAX_BATCH = 64
"""Texts one forward pass encodes at most (sentence-transformers' own batch size)."""


class EmbeddingCache:
    """A thread-safe least-recently-used map (encoder name, text) -> embedding (read-only float32 row).

    Args:
        maxsize: entries kept; the least recently used one leaves first. 0 keeps nothing.
    """

    def __init__(self, maxsize: int = DEFAULT_CACHE_SIZE) -> None:
        if maxsize < 0:
            raise ValueError(f"maxsize must be >= 0, got {maxsize}")
        self.maxsize = maxsize
        self._rows: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: tuple[str, str]) -> np.ndarray | None:
        with self._lock:
            row = self._rows.get(key)
            if row is None:
                self.misses += 1
                return None
            self._rows.move_to_end(key)
            self.hits += 1
            return row

    def put(self, key: tuple[str, str], row: np.ndarray) -> None:
        if self.maxsize == 0:
            return
        row = np.array(row, dtype=np.float32)
        row.setflags(write=False)  # shared by every request that asks for this text
        with self._lock:
            self._rows[key] = row
            self._rows.move_to_end(key)
            while len(self._rows) > self.maxsize:
                self._rows.popitem(last=False)

    def __len__(self) -> int:
        return len(self._rows)


class EncodeBatcher:
    """One thread that runs a text encoder for every caller, batching the texts waiting at each pass.

    Args:
        encoder: the text encoder (its ``encode_text`` is only ever called from this thread).
        max_batch: texts per forward pass at most.
        threads: torch intra-op threads of this thread (torch keeps the setting per thread); None: torch's
            default.
    """

    def __init__(self, encoder: TextEncoder, max_batch: int = MAX_BATCH, threads: int | None = None) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.encoder = encoder
        self.max_batch = max_batch
        self.threads = threads
        self.thread_count: int | None = None
        """torch's intra-op threads as the batching thread runs (set once it started; tests)."""
        self._queue: queue.SimpleQueue[tuple[str, Future[np.ndarray]] | None] = queue.SimpleQueue()
        self._closed = False
        self.passes: list[int] = []
        """Texts encoded by each forward pass (the batching, for tests and benchmarks)."""
        self._thread = threading.Thread(target=self._run, name=f"ssg-encode-{encoder.name}", daemon=True)
        self._thread.start()

    def encode(self, texts: Sequence[str]) -> Float[np.ndarray, "T E"]:
        """Embeddings of ``texts`` (one row each, in order), encoded on the batching thread.

        Raises:
            RuntimeError: the batcher is closed.
            Exception: whatever the encoder raised for the batch holding these texts.
        """
        if self._closed:
            raise RuntimeError(f"the encoder batcher of {self.encoder.name!r} is closed")
        futures: list[Future[np.ndarray]] = []
        for text in texts:
            fut: Future[np.ndarray] = Future()
            self._queue.put((text, fut))
            futures.append(fut)
        if not futures:
            return np.zeros((0, self.encoder.dim), np.float32)
        return np.stack([f.result() for f in futures])

    def close(self) -> None:
        """Stop the thread once the texts already queued are encoded."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
            self._thread.join(timeout=30)

    def _run(self) -> None:
        import torch

        if self.threads is not None:
            torch.set_num_threads(self.threads)
        self.thread_count = torch.get_num_threads()
        while True:
            item = self._queue.get()
            if item is None:
                return
            batch = [item]
            stop = False
            while len(batch) < self.max_batch:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    stop = True
                    break
                batch.append(more)
            self._encode(batch)
            if stop:
                return

    def _encode(self, batch: list[tuple[str, Future[np.ndarray]]]) -> None:
        self.passes.append(len(batch))
        try:
            emb = np.asarray(self.encoder.encode_text([t for t, _ in batch]), dtype=np.float32)
        except BaseException as exc:  # handed to every waiting caller; this thread keeps serving
            for _, fut in batch:
                fut.set_exception(exc)
            return
        for i, (_, fut) in enumerate(batch):
            fut.set_result(emb[i])


class QueryEmbedder:
    """Embeddings of query texts for one process: the LRU cache, then each encoder's batching thread.

    Args:
        cache_size: texts kept (``EmbeddingCache``).
        encoder_threads: torch intra-op threads of each batching thread (``EncodeBatcher``'s ``threads``).
    """

    def __init__(self, cache_size: int = DEFAULT_CACHE_SIZE, encoder_threads: int | None = None) -> None:
        self.cache = EmbeddingCache(cache_size)
        self.encoder_threads = encoder_threads
        self._batchers: dict[str, EncodeBatcher] = {}
        self._lock = threading.Lock()

    def embed(self, encoder: TextEncoder, texts: Sequence[str]) -> Float[np.ndarray, "T E"]:
        """One L2-normalised row per text, in order; texts not cached are encoded together and cached.

        The cache key is (encoder name, text): the runtime loads one encoder per name, so the name is the
        encoder's identity within the process.
        """
        rows: list[np.ndarray | None] = [self.cache.get((encoder.name, t)) for t in texts]
        missing = sorted({t for t, r in zip(texts, rows, strict=True) if r is None})
        if missing:
            fresh = dict(zip(missing, self._batcher(encoder).encode(missing), strict=True))
            for text, row in fresh.items():
                self.cache.put((encoder.name, text), row)
            rows = [fresh[t] if r is None else r for t, r in zip(texts, rows, strict=True)]
        if not rows:
            return np.zeros((0, encoder.dim), np.float32)
        return np.stack([r for r in rows if r is not None])

    def _batcher(self, encoder: TextEncoder) -> EncodeBatcher:
        with self._lock:
            found = self._batchers.get(encoder.name)
            if found is None or found.encoder is not encoder:
                if found is not None:
                    found.close()
                found = EncodeBatcher(encoder, threads=self.encoder_threads)
                self._batchers[encoder.name] = found
            return found

    def batcher(self, name: str) -> EncodeBatcher | None:
        """The batching thread of encoder ``name``, once one text went through it."""
        return self._batchers.get(name)

    def close(self) -> None:
        """Stop every batching thread."""
        with self._lock:
            for b in self._batchers.values():
                b.close()
            self._batchers.clear()
