"""The composition root: the one place that turns settings into the process's long-lived parts.

``Runtime`` owns (or is lent, in tests) the process's Neo4j driver, names the database, sets the options of
READ sessions, and builds the text encoders from the model settings. The worker, the API, the MCP server and
every CLI command take what it gives instead of building their own:

- ``runtime.store()``: the write side (``MapStore``: schema, maps, commits, leases, rehydration);
- ``runtime.reader()``: the read side (``MapReader``) over one READ session with the short retry budget;
- ``runtime.bookmarks``: the process's one bookmark manager, fed by its write sessions and read by every session
  above, so that whatever the process reads starts after the last transaction it committed (causal consistency
  on a cluster);
- ``runtime.text_encoders``: text encoders by encoder name, loaded once per process with the configured
  checkpoints and device, and the embeddings of query texts (``embed``: an LRU cache in front of one batching
  thread per encoder, ``service.query_embeddings``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from types import TracebackType
from typing import Any

import numpy as np
from neo4j import READ_ACCESS, Bookmarks, Driver, GraphDatabase, Session
from neo4j.api import BookmarkManager

from service.config import ModelSettings, Settings, get_settings
from service.errors import ModelUnavailable
from service.pipeline.protocols import TextEncoder
from service.query_embeddings import DEFAULT_CACHE_SIZE, QueryEmbedder
from service.store.cypher_guard import CypherGate, CypherResult
from service.store.reader import MapReader, ReadLimits, SizeCache
from service.store.writer import MapStore

TextEncoderFactory = Callable[[str], TextEncoder]
"""Encoder name -> text encoder (tests pass fakes; the default loads the real model from the settings)."""


class TextEncoders:
    """Text encoders loaded lazily, once per encoder name, shared by every request of the process.

    Args:
        models: where the checkpoints are and which device to use.
        factory: replaces the settings-driven loader (tests).
        cache_size: query texts whose embeddings are kept (``api.text_cache_size``).
        encoder_threads: torch intra-op threads of each encoder's batching thread (``api.encoder_threads``).
    """

    def __init__(
        self,
        models: ModelSettings | None = None,
        factory: TextEncoderFactory | None = None,
        *,
        cache_size: int = DEFAULT_CACHE_SIZE,
        encoder_threads: int | None = None,
    ) -> None:
        self._factory = factory
        self._models = models or ModelSettings()
        self._encoders: dict[str, TextEncoder] = {}
        self._lock = threading.Lock()
        self.queries = QueryEmbedder(cache_size, encoder_threads)
        """The query texts' embeddings: LRU cache and batching threads."""

    def get(self, name: str) -> TextEncoder:
        """The text encoder of the vision-language encoder ``name``.

        Raises:
            InvalidInput: no text encoder of that name exists.
            ModelUnavailable: its checkpoint is not configured or cannot be loaded.
        """
        with self._lock:
            enc = self._encoders.get(name)
            if enc is None:
                enc = self._load(name) if self._factory is None else self._factory(name)
                self._encoders[name] = enc
            return enc

    def embed(self, encoder: TextEncoder, texts: list[str]) -> np.ndarray:
        """Query embeddings (one L2-normalised float32 row per text) from the cache or the encoder's batching
        thread (``QueryEmbedder.embed``); ``encoder`` is one this object gave."""
        return self.queries.embed(encoder, texts)

    def close(self) -> None:
        """Stop the encoders' batching threads."""
        self.queries.close()

    def _load(self, name: str) -> TextEncoder:
        from service.pipeline.encoders import text_encoder_for

        options: dict[str, object] = {"device": self._models.device}
        if name.startswith("maskclip-") and self._models.clip_path is not None:
            options["model_path"] = str(self._models.clip_path)
        try:
            return text_encoder_for(name, **options)
        except ImportError as exc:
            # The core install (`pip install ssg-mapping`) serves everything but text queries.
            raise ModelUnavailable(
                f"text queries on maps of encoder {name!r} need PyTorch and the sentence encoder, which this "
                f"installation lacks ({exc}); install the api extra: pip install 'ssg-mapping[api]'"
            ) from exc


class Runtime:
    """The process's driver, database, session options and text encoders, from one ``Settings``.

    With a routing URI (``neo4j://``, ``neo4j+s://``) the driver sends READ sessions (the API's, the MCP
    tools', agents' Cypher) to the cluster's readers and write transactions (commits, leases) to the leader;
    with ``bolt://`` everything goes to the one server. Either way every session starts from ``bookmarks``
    (which only the write side feeds), so a read that follows a write of this process (a worker reloading its
    state, the API after a write it made) waits until the server it reads from holds that write.

    Args:
        settings: the service settings.
        driver: a driver owned by the caller (tests); ``None``: use :meth:`open`.
        text_encoder_factory: replaces the settings-driven text encoders (tests).
    """

    def __init__(
        self,
        settings: Settings,
        driver: Driver,
        *,
        text_encoder_factory: TextEncoderFactory | None = None,
        owns_driver: bool = False,
        uri: str | None = None,
    ) -> None:
        self.settings = settings
        self.driver = driver
        self.uri = uri
        """The server's Bolt URI without user information (``None`` when the driver was lent)."""
        self._owns_driver = owns_driver
        self.text_encoders = TextEncoders(
            settings.models,
            text_encoder_factory,
            cache_size=settings.api.text_cache_size,
            encoder_threads=settings.api.encoder_threads,
        )
        self.sizes = SizeCache()
        self.bookmarks: BookmarkManager = GraphDatabase.bookmark_manager()
        """The process's bookmarks: every session the runtime opens starts after its last commit (read sessions
        only read them, ``read_session``)."""
        self._store: MapStore | None = None
        self._cypher_gate: CypherGate | None = None
        self._gate_lock = threading.Lock()

    @classmethod
    def open(
        cls,
        settings: Settings | None = None,
        *,
        start_local: bool = True,
        text_encoder_factory: TextEncoderFactory | None = None,
    ) -> Runtime:
        """Create the process's driver from the settings (starting the local Neo4j when none is configured).

        Raises:
            InvalidInput: ``NEO4J_URI`` is malformed or the credentials are refused.
            StoreUnavailable: the server does not answer.
        """
        from service.store.driver import create_driver, redact_uri, resolve_uri

        settings = settings or get_settings()
        uri = resolve_uri(settings, start_local=start_local)
        driver = create_driver(settings, uri=uri)
        return cls(
            settings,
            driver,
            text_encoder_factory=text_encoder_factory,
            owns_driver=True,
            uri=redact_uri(uri),
        )

    @property
    def database(self) -> str:
        """The database inside the DBMS that holds the maps."""
        return self.settings.neo4j.database

    def store(self) -> MapStore:
        """The write side, one per runtime (it caches map specs and its warm-up)."""
        if self._store is None:
            self._store = MapStore(self.driver, self.database, bookmarks=self.bookmarks)
        return self._store

    def read_session(self) -> Session:
        """A READ session on the database (routed to a reader on a cluster, after the process's last commit),
        retrying a transient failure for ``neo4j.read_retry_s`` at most.

        It starts from the bookmarks the process holds but gives none back: a read transaction's bookmark is
        the database's latest commit, whoever made it, and a BEGIN with it waits until every commit before
        that one has closed. Fed back into the process's manager, each API request would wait for the
        worker commits in flight when the previous one ran (8 writers: most of a text query's time went to
        BEGIN, ``ssg bench fleet``). So reads follow this process's writes, not each other.
        """
        return self.driver.session(
            database=self.database,
            default_access_mode=READ_ACCESS,
            max_transaction_retry_time=self.settings.neo4j.read_retry_s,
            bookmarks=Bookmarks.from_raw_values(self.bookmarks.get_bookmarks()),
        )

    @contextmanager
    def reader(self) -> Iterator[MapReader]:
        """The read side over one READ session, closed on exit (one per request or tool call)."""
        with self.read_session() as session:
            yield MapReader(
                session,
                limits=self.read_limits(),
                sizes=self.sizes,
            )

    def read_limits(self) -> ReadLimits:
        """The time, row and byte limits of agents' Cypher, from the API settings."""
        api = self.settings.api
        return ReadLimits(
            cypher_timeout_s=api.cypher_timeout_s,
            cypher_row_limit=api.cypher_row_limit,
            cypher_max_bytes=api.cypher_max_bytes,
        )

    def cypher_gate(self) -> CypherGate:
        """The process's gate of agents' Cypher (created on first use)."""
        with self._gate_lock:
            if self._cypher_gate is None:
                self._cypher_gate = CypherGate(self.read_session, self.settings.api.cypher_concurrency)
            return self._cypher_gate

    def cypher(self, query: str, params: Mapping[str, Any]) -> CypherResult:
        """One agent's read-only Cypher query through the process's gate (``cypher_guard.CypherGate``).

        Raises:
            Overloaded: ``api.cypher_concurrency`` queries are running.
            QueryTimeout: no answer within ``api.cypher_timeout_s`` + 0.25 s.
            QueryRefused: a guard or Neo4j refused it, or the answer passed ``api.cypher_max_bytes``.
        """
        gate = self.cypher_gate()
        limits = self.read_limits()
        return gate.run(
            query,
            params,
            timeout_s=limits.cypher_timeout_s,
            row_limit=limits.cypher_row_limit,
            max_bytes=limits.cypher_max_bytes,
        )

    def close(self) -> None:
        """Stop the Cypher gate's and the encoders' threads; close the driver when this runtime created it."""
        if self._cypher_gate is not None:
            self._cypher_gate.close()
        self.text_encoders.close()
        if self._owns_driver:
            self.driver.close()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
