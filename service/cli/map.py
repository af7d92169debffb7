"""``ssg map``: the worker. Frames -> perception -> association -> one Neo4j transaction per frame."""

from __future__ import annotations

import dataclasses
import logging
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Protocol

import typer

from service.cli.source_options import DepthScale, End, FormatOption, Start, Stride

if TYPE_CHECKING:
    from service.runtime import Runtime
    from service.worker import WorkerReport


Nice = Annotated[
    int | None,
    typer.Option(
        "--nice",
        help="Lower the worker's CPU priority by this much (0..19, os.nice) so that an API on the same cores "
        "answers first (default: SSG_WORKER__NICE, else 0).",
    ),
]
"""``--nice`` of the worker commands (``ssg map``, ``ssg drain``), applied by ``lower_priority_first``."""


Preset = Annotated[
    str,
    typer.Option(
        "--preset",
        help="Perception preset: offline (CPU, shipped weights), mobilesam (CPU, MobileSAM), paper, oracle.",
    ),
]
ConfigFile = Annotated[
    Path | None,
    typer.Option("--config", help="TOML/JSON/YAML file with 'pipeline' and/or 'mapping' sections."),
]
LeaseTtl = Annotated[
    float, typer.Option("--lease-ttl", min=0.5, help="Seconds the writer lease lives between renewals.")
]
LogLevel = Annotated[
    str, typer.Option("--log-level", help="Log level on stderr: debug, info, warning or error.")
]
PipelineDepth = Annotated[
    int,
    typer.Option(
        "--pipeline-depth",
        min=0,
        help="Frames perceived ahead of the commits (on a perception thread); 0: one frame at a time.",
    ),
]
ConnectTimeout = Annotated[
    float,
    typer.Option("--connect-timeout", min=0.0, help="Seconds to keep trying to reach Neo4j at start."),
]
"""The options the worker commands (``ssg map``, ``ssg drain``) share, declared once."""


def map_command(
    source: Annotated[
        str,
        typer.Option(
            "--source",
            help="FORMAT:PATH (sim, tum, replica, scannet, 3rscan, rosbag), a dataset path, or spool:MAP_ID "
            "for the frames ingested through the API.",
        ),
    ],
    map_id: Annotated[str, typer.Option("--map-id", help="The map to write (created on first use).")],
    preset: Preset = "offline",
    config: ConfigFile = None,
    frames: Annotated[
        int | None, typer.Option("--frames", min=1, help="Stop after this many frames of the source.")
    ] = None,
    name: Annotated[str, typer.Option("--name", help="Human-readable name of a new map.")] = "",
    follow: Annotated[
        bool, typer.Option("--follow", help="With spool:MAP_ID, keep waiting for new frames.")
    ] = False,
    lease_ttl: LeaseTtl = 30.0,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")] = True,
    stride: Stride = 1,
    start: Start = 0,
    end: End = None,
    depth_scale: DepthScale = None,
    option: FormatOption = None,
    log_level: LogLevel = "info",
    log_every: Annotated[
        int,
        typer.Option("--log-every", min=1, help="Without a terminal, log progress every this many frames."),
    ] = 50,
    pipeline_depth: PipelineDepth = 2,
    connect_timeout: ConnectTimeout = 30.0,
    nice: Nice = None,
) -> None:
    """Map a source into a map, resuming after its last committed frame (safe to kill and run again).

    The source options are those of ``ssg inspect``: check a recording there, then map it with the same ones.
    On SIGTERM (or Ctrl-C) the worker stops, gives its lease back and logs what it did; rerunning resumes.
    """
    from service.sources import SourceOptions
    from service.worker import WorkerOptions

    configure_logging(log_level)
    lower_priority_first(nice)
    cli = SourceOptions.from_cli(stride=stride, start=start, end=end, depth_scale=depth_scale, option=option)
    options = WorkerOptions(
        name=name,
        lease_ttl_s=lease_ttl,
        frames=frames,
        progress=progress,
        log_every=log_every,
        pipeline_depth=pipeline_depth,
    )
    _run(source, follow, cli, map_id, preset, config, options, connect_timeout)


def lower_priority_first(nice: int | None) -> None:
    """Lower the worker's CPU priority by ``--nice`` (None: ``SSG_WORKER__NICE``) before any thread starts.

    Raises:
        InvalidInput: the option or the variable outside 0..19.
    """
    from service import priority
    from service.config import get_settings

    priority.lower_priority(
        priority.check_nice(nice, "--nice") if nice is not None else get_settings().worker.nice
    )


def _identity(source: str, options: Any) -> Any:
    """The recording's identity (``service.sources.identity``): its first frames as the format reads them,
    whatever frames ``options`` select; None for the spool."""
    from service.sources.identity import identify
    from service.worker import open_frames

    if source.startswith("spool:"):
        return None
    return identify(
        source, open_frames(source, options=dataclasses.replace(options, stride=1, start=0, end=None))
    )


def _run(
    source: str,
    follow: bool,
    source_options: Any,
    map_id: str,
    preset: str,
    config: Path | None,
    options: Any,
    connect_timeout: float,
) -> None:
    """Open the source, connect (failing after ``connect_timeout``), build the pipeline, run the worker, print
    its summary."""
    from service.mapping.config import load_mapping_config
    from service.mapping.up_axis import resolve_up
    from service.worker import Worker, WorkerReport, build_pipeline, open_frames

    mapping = load_mapping_config(config, preset)
    source_frames = open_frames(source, follow=follow, options=source_options)
    # mapping.up unset: the source's up (a generated sequence's own, auto for TUM, +z otherwise).
    mapping = mapping.model_copy(update={"up": resolve_up(mapping.up, source_frames)})
    options = dataclasses.replace(options, source=_identity(source, source_options))
    report = WorkerReport(map_id=map_id)
    with _summary_on_stop(report), _connect(connect_timeout, report) as runtime:
        log.info(
            "mapping source %s into map %s with preset %s; Neo4j %s, database %s",
            getattr(source_frames, "name", source),
            map_id,
            preset,
            runtime.uri,
            runtime.database,
        )
        pipeline = build_pipeline(preset, config, up=mapping.up)
        Worker(runtime.store(), map_id, pipeline, mapping, options, report).run(source_frames)
    typer.echo(report.summary())


log = logging.getLogger("service.worker")


def _connect(timeout_s: float, report: WorkerReport) -> Runtime:
    """The runtime, retrying an unreachable Neo4j for ``timeout_s`` (each retry logged, counted in ``report``).

    A wrong NEO4J_URI should say so within seconds, not after the store-outage budget of a running worker.

    Raises:
        InvalidInput: ``NEO4J_URI`` is malformed or the credentials are refused (no retry).
        StoreUnavailable: Neo4j did not answer in time; the message names the URI.
    """
    from service.errors import StoreUnavailable
    from service.runtime import Runtime
    from service.worker import RetryPolicy, with_retry

    policy = RetryPolicy(first_s=0.5, max_s=4.0, give_up_s=timeout_s)
    try:
        return with_retry(Runtime.open, "connect", policy, report)
    except StoreUnavailable as exc:
        raise StoreUnavailable(
            f"{exc.__cause__ or exc}; gave up after {policy.give_up_s:g} s: check NEO4J_URI and that Neo4j "
            "runs there, or wait longer with --connect-timeout"
        ) from exc


LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: str) -> None:
    """Log the service's records (logger ``service``) to stderr at ``level``, once per process.

    Raises:
        InvalidInput: an unknown level name.
    """
    from service.errors import InvalidInput

    value = logging.getLevelName(level.upper())
    if not isinstance(value, int):
        raise InvalidInput(f"--log-level {level!r}: expected debug, info, warning or error")
    logger = logging.getLogger("service")
    logger.setLevel(value)
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter(LOG_FORMAT))
        logger.addHandler(handler)


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is when a record is emitted (a test runner swaps it per command)."""

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, _value: Any) -> None:
        pass


class _Summarised(Protocol):
    def summary(self) -> str: ...


@contextmanager
def _summary_on_stop(report: _Summarised) -> Iterator[None]:
    """Turn SIGTERM into an orderly stop (the worker's ``finally`` blocks give the lease back), then log the
    run's summary (a ``WorkerReport``'s, or ``ssg drain``'s) and exit 143 (130 for Ctrl-C)."""

    def stop(signum: int, _frame: object) -> None:
        raise _Stopped(signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    except (_Stopped, KeyboardInterrupt) as exc:
        signum = exc.signum if isinstance(exc, _Stopped) else signal.SIGINT
        log.warning(
            "stopped by %s: %s; rerunning the same command resumes after the last committed frame",
            signal.Signals(signum).name,
            report.summary(),
        )
        raise typer.Exit(128 + signum) from None
    finally:
        signal.signal(signal.SIGTERM, previous)


class _Stopped(BaseException):
    """SIGTERM arrived (a BaseException, like KeyboardInterrupt, so that no ``except Exception`` swallows it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum
