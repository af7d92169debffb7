"""``ssg api`` (the HTTP query service), ``ssg mcp`` (the MCP server on stdio), ``ssg keys`` (API keys)."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from service.config import get_settings

keys_app = typer.Typer(help="API keys (stored hashed; roles read < write < admin).", no_args_is_help=True)


def api_command(
    host: Annotated[
        str | None,
        typer.Option(help="Bind address (default 127.0.0.1; elsewhere every endpoint needs a key)."),
    ] = None,
    port: Annotated[int | None, typer.Option(help="TCP port (default 8000).")] = None,
    open_reads: Annotated[
        bool | None,
        typer.Option("--open-reads/--closed-reads", help="Reads without a key (default: only on loopback)."),
    ] = None,
    log_level: Annotated[str, typer.Option(help="uvicorn log level.")] = "info",
) -> None:
    """Serve the query API with uvicorn: objects, text queries, read-only Cypher, history, ingest."""
    import uvicorn

    from service.api.app import create_app

    settings = get_settings()
    updates = {
        k: v for k, v in {"host": host, "port": port, "open_reads": open_reads}.items() if v is not None
    }
    settings = settings.model_copy(update={"api": settings.api.model_copy(update=updates)})
    app = create_app(settings)
    uvicorn.run(app, host=settings.api.host, port=settings.api.port, log_level=log_level)


def mcp_command() -> None:
    """Serve the MCP tools (the HTTP API's reads: maps, objects, text and label queries, Cypher, history, schema) on stdio."""
    from service.mcp_server import serve_stdio
    from service.runtime import Runtime

    with Runtime.open(get_settings()) as runtime:
        serve_stdio(runtime)


@keys_app.command("add")
def keys_add(
    role: Annotated[str, typer.Option(help="read, write or admin.")] = "read",
    name: Annotated[str, typer.Option(help="A label for the key (who or what uses it).")] = "",
) -> None:
    """Create a key and print it once (only its hash is stored)."""
    from service.api.security import KeyStore, Role, keys_file
    from service.errors import InvalidInput

    try:
        r = Role(role)
    except ValueError as exc:
        raise InvalidInput(f"role {role!r} is not one of read, write, admin") from exc
    key, rec = KeyStore(keys_file(get_settings())).add(r, name=name)
    typer.echo(key)
    typer.echo(f"key id {rec.key_id}, role {rec.role.value}; store it now, it is not shown again", err=True)


@keys_app.command("list")
def keys_list() -> None:
    """List key ids, names, roles and state (never the keys)."""
    from service.api.security import KeyStore, keys_file

    path = keys_file(get_settings())
    keys = KeyStore(path).load()
    if not keys:
        typer.echo(f"no keys in {path}")
    for k in keys:
        state = (
            "active"
            if k.revoked_at is None
            else "revoked " + time.strftime("%Y-%m-%d %H:%M", time.gmtime(k.revoked_at))
        )
        created = time.strftime("%Y-%m-%d %H:%M", time.gmtime(k.created_at))
        typer.echo(f"{k.key_id}  {k.role.value:<5}  {state:<24}  created {created}  {k.name}")


@keys_app.command("revoke")
def keys_revoke(key_id: Annotated[str, typer.Argument(help="Key id from `ssg keys list`.")]) -> None:
    """Revoke a key: requests carrying it get 401 from then on."""
    from service.api.security import KeyStore, keys_file

    k = KeyStore(keys_file(get_settings())).revoke(key_id)
    typer.echo(f"revoked {k.key_id} ({k.role.value} {k.name})")
