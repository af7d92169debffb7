"""One settings object for the whole service, read from the environment through a cached function.

Neo4j connection settings honour the variable names that Neo4j's own tools use (``NEO4J_URI``,
``NEO4J_USER`` or ``NEO4J_USERNAME``, ``NEO4J_PASSWORD``, ``NEO4J_DATABASE``); everything else uses the ``SSG_``
prefix with ``__`` for nesting (``SSG_API__PORT=9000``). Nothing happens at import time.

One data directory, ``SSG_HOME`` (default: ``var/`` of the checkout), holds everything the service keeps on
disk unless a setting moves one part elsewhere: ``api_keys.json`` (``SSG_API__API_KEYS_FILE``), ``spool/``
with each map's dead-letter folder (``SSG_API__SPOOL_DIR``), ``neo4j/``, the local Neo4j's data
(``SSG_LOCAL_NEO4J__DATA_DIR``), and ``demo/`` sequences.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, BaseModel, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def default_home() -> Path:
    """The data directory when ``SSG_HOME`` is not set: ``var/`` of the checkout."""
    return PROJECT_ROOT / "var"


class Neo4jSettings(BaseSettings):
    """How to reach the graph store."""

    model_config = SettingsConfigDict(extra="ignore")

    uri: str | None = Field(default=None, validation_alias=AliasChoices("NEO4J_URI", "SSG_NEO4J__URI"))
    """Bolt URI of an existing Neo4j. Unset: the project's local Neo4j, started on demand (embedded default)."""
    user: str = Field(
        default="neo4j", validation_alias=AliasChoices("NEO4J_USER", "NEO4J_USERNAME", "SSG_NEO4J__USER")
    )
    """User name; ignored by the local instance unless a password is configured."""
    password: SecretStr | None = Field(
        default=None, validation_alias=AliasChoices("NEO4J_PASSWORD", "SSG_NEO4J__PASSWORD")
    )
    """Password. Unset: no authentication (only acceptable on the loopback development instance)."""
    database: str = Field(
        default="neo4j", validation_alias=AliasChoices("NEO4J_DATABASE", "SSG_NEO4J__DATABASE")
    )
    """Database name inside the DBMS."""
    read_retry_s: float = Field(default=2.0, gt=0)
    """How long a READ transaction (an API request, an MCP tool call) retries a transient store failure before
    it fails (503): the driver's default, 30 s, would hold every request of an outage for half a minute."""


class LocalNeo4jSettings(BaseModel):
    """The project-owned Neo4j launched from Maven Central jars (``ssg neo4j start``)."""

    data_dir: Path = Field(default_factory=lambda: default_home() / "neo4j")
    """Directory holding the database files, the pid file and the log (default: ``$SSG_HOME/neo4j``)."""
    bolt_port: int = 7687
    """Bolt port on 127.0.0.1."""
    heap: str = "2g"
    """JVM heap (-Xmx); 2 GiB suits a 24 GiB machine that also runs the models."""
    pagecache: str = "2g"
    """Neo4j page cache size."""
    start_timeout_s: float = 120.0
    """How long ``start`` waits for Bolt to answer."""


class ApiSettings(BaseModel):
    """The FastAPI query service."""

    host: str = "127.0.0.1"
    """Bind address. Anything but loopback makes every endpoint require a key unless ``open_reads``."""
    port: int = 8000
    """TCP port."""
    open_reads: bool | None = None
    """Reads without a key. Default: true on loopback, false elsewhere."""
    api_keys_file: Path | None = None
    """JSON file of hashed API keys with roles (written by ``ssg keys add``; default: ``$SSG_HOME/api_keys.json``)."""
    cors_origins: list[str] = Field(default_factory=list)
    """Origins allowed by CORS; empty: CORS off."""
    cypher_timeout_s: float = 5.0
    """Time limit of one read-only Cypher query."""
    cypher_row_limit: int = 1000
    """Rows returned at most by one Cypher query."""
    cypher_max_bytes: int = 16_000_000
    """Bytes of JSON rows one Cypher answer holds at most; past it fetching stops and the answer is an error."""
    cypher_concurrency: int = 4
    """Cypher queries running at once at most; more get 429 at once, so that /cypher cannot starve the API."""
    text_cache_size: int = Field(default=4096, ge=0)
    """Query texts whose embeddings the API keeps (least recently used first out; 0: none)."""
    encoder_threads: int = Field(default=1, ge=1, le=256)
    """torch intra-op threads of each text encoder's batching thread (the only thread that runs it). One: a
    query's text is a few tokens, concurrent requests already use the cores, and on cores shared with Neo4j
    and workers the threads of one pass wait for each other."""
    spool_dir: Path = Field(default_factory=lambda: default_home() / "spool")
    """Durable ingest spool drained by the worker, with each map's dead-letter folder (default:
    ``$SSG_HOME/spool``)."""
    spool_max_frames: int = 256
    """Frames waiting in the spool at most before ingest answers 429."""
    max_upload_mb: float = 64.0
    """Largest accepted ingest request."""


class ModelSettings(BaseModel):
    """Where the checkpoints of the learned models are (nothing is downloaded at run time)."""

    clip_path: Path | None = None
    """CLIP checkpoint (transformers format) used by MaskCLIP maps; the API's text queries on such maps need it."""
    device: str = "cpu"
    """Device of the text encoders the API loads."""


class WorkerSettings(BaseModel):
    """The mapping worker (``ssg map``)."""

    nice: int = 0
    """Niceness added to the worker process at start (``os.nice``; ``ssg map --nice`` overrides it): a batch
    worker beside an interactive API on the same cores, e.g. 10, leaves the API the CPU it asks for and takes
    the rest (``service.priority`` says what it does not cover). 0: the priority it was started with."""

    @field_validator("nice", mode="before")
    @classmethod
    def _nice(cls, value: object) -> int:
        from service.priority import check_nice

        return check_nice(value, "SSG_WORKER__NICE")  # InvalidInput, not a ValueError: the CLI prints it


class Settings(BaseSettings):
    """All settings of the service."""

    model_config = SettingsConfigDict(
        env_prefix="SSG_", env_nested_delimiter="__", extra="ignore", populate_by_name=True
    )

    env: str = "development"
    """``development`` or ``production``; production refuses default or missing secrets."""
    neo4j: Neo4jSettings = Field(default_factory=Neo4jSettings)
    local_neo4j: LocalNeo4jSettings = Field(default_factory=LocalNeo4jSettings)
    api: ApiSettings = Field(default_factory=ApiSettings)
    models: ModelSettings = Field(default_factory=ModelSettings)
    worker: WorkerSettings = Field(default_factory=WorkerSettings)
    home: Path = Field(default_factory=default_home, validation_alias="SSG_HOME")
    """The one data directory (``SSG_HOME``): API keys, spool and dead letter, local Neo4j data, demo runs."""

    @model_validator(mode="after")
    def _parts_under_home(self) -> Settings:
        """Put the parts not set on their own under ``home``."""
        if "data_dir" not in self.local_neo4j.model_fields_set:
            self.local_neo4j.data_dir = self.home / "neo4j"
        if "spool_dir" not in self.api.model_fields_set:
            self.api.spool_dir = self.home / "spool"
        return self  # the key file: ``service.api.security.keys_file``


WEAK_PASSWORDS = frozenset({"neo4j", "password", "changeme", "secret", "admin", "test"})


def check_production(settings: Settings) -> None:
    """Refuse to run in production with a missing or well-known Neo4j password.

    Raises:
        InvalidInput: ``SSG_ENV=production`` and ``NEO4J_PASSWORD`` is unset, shorter than 8 characters or a
            well-known default.
    """
    from service.errors import InvalidInput

    if settings.env != "production":
        return
    pw = settings.neo4j.password.get_secret_value() if settings.neo4j.password else ""
    if len(pw) < 8 or pw.lower() in WEAK_PASSWORDS:
        raise InvalidInput(
            "SSG_ENV=production needs NEO4J_PASSWORD set to a non-default password of at least 8 characters"
        )


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings; tests call ``get_settings.cache_clear()`` after changing the environment."""
    return Settings()
