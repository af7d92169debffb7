"""``ssg neo4j start|stop|status``: the project's local Neo4j (real engine from Maven Central jars)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from service.config import get_settings

app = typer.Typer(
    help="Run the local Neo4j 5.26 engine on 127.0.0.1 (no container engine needed).", no_args_is_help=True
)

DataOpt = Annotated[Path | None, typer.Option("--data", help="Data directory (default: $SSG_HOME/neo4j).")]


@app.command()
def start(
    data: DataOpt = None,
    bolt_port: Annotated[
        int | None, typer.Option("--bolt-port", help="Bolt port on 127.0.0.1 (default 7687).")
    ] = None,
    heap: Annotated[str | None, typer.Option(help="JVM heap, e.g. 2g.")] = None,
    pagecache: Annotated[str | None, typer.Option(help="Page cache size, e.g. 2g.")] = None,
) -> None:
    """Start Neo4j in the background, wait until Bolt answers, print the URI."""
    from service.store import local_neo4j

    s = get_settings()
    local = s.local_neo4j
    password = s.neo4j.password.get_secret_value() if s.neo4j.password else None
    inst = local_neo4j.start(
        data or local.data_dir,
        bolt_port=bolt_port or local.bolt_port,
        heap=heap or local.heap,
        pagecache=pagecache or local.pagecache,
        password=password,
        timeout_s=local.start_timeout_s,
    )
    typer.echo(inst.uri)
    if not password:
        typer.echo("authentication is off (loopback only); set NEO4J_PASSWORD to turn it on", err=True)


@app.command()
def stop(data: DataOpt = None) -> None:
    """Stop the instance of the data directory cleanly."""
    from service.store import local_neo4j

    d = data or get_settings().local_neo4j.data_dir
    typer.echo("stopped" if local_neo4j.stop(d) else f"no local Neo4j was running for {d.resolve()}")


@app.command()
def status(data: DataOpt = None) -> None:
    """Say whether the instance of the data directory runs, and where. Exit code 1 when it does not."""
    from service.store import local_neo4j

    inst = local_neo4j.status(data or get_settings().local_neo4j.data_dir)
    if inst.running:
        typer.echo(f"running pid={inst.pid} uri={inst.uri} data={inst.data_dir}")
    else:
        stale = f" (stale pid file for {inst.pid} removed on next start)" if inst.pid else ""
        typer.echo(f"not running{stale} data={inst.data_dir}")
        raise typer.Exit(1)
