"""Query embeddings: the LRU cache keyed by (encoder, text) and the batching encoder thread."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from service.query_embeddings import EmbeddingCache, EncodeBatcher, QueryEmbedder
from tests.api.conftest import FakeTextEncoder


class GatedEncoder(FakeTextEncoder):
    """A fake encoder whose first pass waits for ``release``, so that texts pile up behind it."""

    def __init__(self) -> None:
        super().__init__()
        self.entered = threading.Event()
        self.release = threading.Event()
        self.batches: list[list[str]] = []

    def encode_text(self, texts: list[str]) -> np.ndarray:
        self.batches.append(list(texts))
        self.entered.set()
        assert self.release.wait(10)
        return super().encode_text(texts)


def test_cache_keeps_the_most_recently_used_texts() -> None:
    cache = EmbeddingCache(maxsize=2)
    for text in ("a", "b"):
        cache.put(("enc", text), np.ones(3))
    assert cache.get(("enc", "a")) is not None  # "a" is now the most recent
    cache.put(("enc", "c"), np.ones(3))
    assert cache.get(("enc", "b")) is None and cache.get(("enc", "a")) is not None
    assert len(cache) == 2 and (cache.hits, cache.misses) == (2, 1)
    row = cache.get(("enc", "c"))
    assert row is not None and not row.flags.writeable  # shared rows cannot be changed by a caller
    assert cache.get(("other", "c")) is None  # the encoder is part of the key
    with pytest.raises(ValueError, match="maxsize"):
        EmbeddingCache(maxsize=-1)


def test_repeated_texts_are_encoded_once_and_match_the_encoder() -> None:
    enc = FakeTextEncoder()
    embedder = QueryEmbedder(cache_size=8)
    try:
        first = embedder.embed(enc, ["a red mug", "a table", "a red mug"])
        assert enc.calls == 1  # one pass for the two distinct texts
        again = embedder.embed(enc, ["a table", "a red mug"])
        assert enc.calls == 1
        np.testing.assert_array_equal(first[0], first[2])
        np.testing.assert_array_equal(again, first[[1, 0]])
        np.testing.assert_allclose(again, enc.encode_text(["a table", "a red mug"]), atol=1e-7)
        other = FakeTextEncoder(name="other-encoder")
        embedder.embed(other, ["a red mug"])
        assert other.calls == 1  # another encoder's texts are its own
        assert embedder.embed(enc, []).shape == (0, enc.dim)
    finally:
        embedder.close()


def test_texts_waiting_behind_a_pass_are_encoded_in_one_batch() -> None:
    enc = GatedEncoder()
    batcher = EncodeBatcher(enc)
    results: dict[str, np.ndarray] = {}

    def query(text: str) -> None:
        results[text] = batcher.encode([text])[0]

    first = threading.Thread(target=query, args=("mug",))
    first.start()
    assert enc.entered.wait(10)  # the thread is inside the first pass
    rest = [threading.Thread(target=query, args=(t,)) for t in ("table", "chair", "lamp", "mug lamp")]
    for t in rest:
        t.start()
    while sum(len(b) for b in enc.batches) < 1 or batcher._queue.qsize() < 4:
        threading.Event().wait(0.01)
    enc.release.set()
    for t in [first, *rest]:
        t.join(10)
    batcher.close()
    assert batcher.passes == [1, 4] and sorted(enc.batches[1]) == ["chair", "lamp", "mug lamp", "table"]
    for text, row in results.items():
        np.testing.assert_allclose(row, FakeTextEncoder().encode_text([text])[0], atol=1e-7)


def test_an_encoder_failure_reaches_its_callers_and_the_thread_goes_on() -> None:
    class Failing(FakeTextEncoder):
        def encode_text(self, texts: list[str]) -> np.ndarray:
            if "bad" in texts:
                raise RuntimeError("model fell over")
            return super().encode_text(texts)

    batcher = EncodeBatcher(Failing())
    with pytest.raises(RuntimeError, match="fell over"):
        batcher.encode(["bad"])
    assert batcher.encode(["mug"]).shape == (1, 384)
    batcher.close()
    with pytest.raises(RuntimeError, match="closed"):
        batcher.encode(["mug"])


def test_the_batching_thread_runs_the_encoder_on_its_own_intra_op_threads() -> None:
    import torch

    from service.config import Settings
    from service.runtime import TextEncoders

    seen: list[int] = []

    class Counting(FakeTextEncoder):
        def encode_text(self, texts: list[str]) -> np.ndarray:
            seen.append(torch.get_num_threads())
            return super().encode_text(texts)

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        enc = Counting()
        # The API's default (api.encoder_threads = 1) reaches the batching thread; the caller keeps its own.
        encoders = TextEncoders(factory=lambda name: enc, encoder_threads=Settings().api.encoder_threads)
        encoders.queries.embed(enc, ["a red mug"])
        batcher = encoders.queries.batcher(enc.name)
        assert batcher is not None and (batcher.threads, batcher.thread_count) == (1, 1)
        assert seen == [1] and torch.get_num_threads() == 2
        encoders.queries.close()
        with pytest.raises(ValueError, match="threads"):
            EncodeBatcher(enc, threads=0)
    finally:
        torch.set_num_threads(before)
