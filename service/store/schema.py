"""The graph's schema: constraints, indexes, the vector index and the recorded schema version.

``apply_schema`` is idempotent (every statement ``IF NOT EXISTS``); the version it records is the version of the
graph model in ``cypher/README.md``. A database made under another version is not migrated: rebuild its maps.
"""

from __future__ import annotations

from neo4j import ManagedTransaction, Session

import cypher
from service.errors import Conflict, InvalidInput

SCHEMA_VERSION = 3
"""Version of the graph model in ``cypher/README.md``; stored on the ``:SchemaVersion`` node and on each map."""
SCHEMA_NODE_ID = "ssg"
VECTOR_INDEX = "object_embedding"
VECTOR_PROPERTY = "embedding_indexed"
EMBEDDING_REFRESH_COSINE = 0.99
"""The vector index holds ``Object.embedding_indexed``, a copy of the exact running-mean ``Object.embedding``
written after the object is created and again only when the cosine between the copy and the new exact
embedding falls below this. An object's embedding changes with every observation, and every index write is
an HNSW insert (about 1 ms of server CPU per 512-d vector, plus the background merges it causes), while an
observation of a known object moves its mean by far less than that. The commit only queues such objects
(``:IndexPending``); ``MapStore.index_embeddings`` writes the copies. Text queries take candidates from the
index plus the queued objects and re-score them with the exact embedding, so only the candidate order can lag,
by at most this."""
MAX_EMBEDDING_DIM = 4096
"""Neo4j 5.26's limit for vector indexes."""
HNSW_M = 16
HNSW_EF_CONSTRUCTION = 32
"""HNSW build beam of the vector index. Lucene's default (100) made index inserts the largest cost of writing
embeddings (about 1 ms of server CPU per 512-d vector on a 10k-vector index). Measured on 9,000 clustered 512-d
vectors: 100 -> 27 ms CPU per 30-vector batch, recall@10 0.940; 32 -> 18 ms, recall@10 0.943; 16 -> 14 ms,
recall@10 0.907."""


def apply_schema(session: Session, embedding_dim: int) -> None:
    """Create the constraints and indexes (idempotent) and record the schema version.

    Raises:
        InvalidInput: the dimension is not in 1..4096.
        Conflict: the vector index exists with another dimension or on another property.
    """
    if not isinstance(embedding_dim, int) or not 1 <= embedding_dim <= MAX_EMBEDDING_DIM:
        raise InvalidInput(
            f"embedding_dim must be an integer in 1..{MAX_EMBEDDING_DIM}, got {embedding_dim!r}"
        )
    existing = session.run(cypher.load("schema/show_vector_index"), name=VECTOR_INDEX).single()
    if existing is not None and int(existing["dim"]) != embedding_dim:
        raise Conflict(
            f"the vector index {VECTOR_INDEX!r} of this database has dimension {existing['dim']}, "
            f"but the configured encoder gives {embedding_dim}-d embeddings; use a database made with "
            f"this encoder (or drop the index and re-embed the objects)"
        )
    if existing is not None and list(existing["properties"]) != [VECTOR_PROPERTY]:
        raise Conflict(
            f"the vector index {VECTOR_INDEX!r} of this database is on {list(existing['properties'])}, not "
            f"[{VECTOR_PROPERTY!r}]: the database was made under an older schema; rebuild its maps in a new "
            f"database (see cypher/README.md)"
        )
    for statement in cypher.statements("schema/constraints"):
        session.run(statement).consume()
    session.run(
        cypher.load("schema/vector_index"),
        dim=embedding_dim,
        hnsw_m=HNSW_M,
        ef_construction=HNSW_EF_CONSTRUCTION,
    ).consume()
    session.run(cypher.load("schema/await_indexes"), timeout_s=120).consume()
    session.execute_write(_set_version, embedding_dim)


def _set_version(tx: ManagedTransaction, embedding_dim: int) -> None:
    tx.run(
        cypher.load("schema/set_version"), id=SCHEMA_NODE_ID, version=SCHEMA_VERSION, dim=embedding_dim
    ).consume()


def schema_dim(tx: ManagedTransaction) -> int | None:
    """The embedding dimension recorded by ``apply_schema`` (None before the first)."""
    rec = tx.run(cypher.load("schema/get_version"), id=SCHEMA_NODE_ID).single()
    return None if rec is None or rec["embedding_dim"] is None else int(rec["embedding_dim"])
