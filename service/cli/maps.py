"""``ssg maps list|delete``: the maps in the database, and deleting one with everything it holds."""

from __future__ import annotations

from typing import Annotated

import typer

app = typer.Typer(help="Maps in the database: list them, delete one.", no_args_is_help=True)


@app.command("list")
def list_maps() -> None:
    """Every map with its encoder, last frame and alive objects."""
    from service.runtime import Runtime

    with Runtime.open() as runtime, runtime.reader() as reader:
        for m in reader.list_maps():
            typer.echo(f"{m.map_id}\t{m.encoder}\tlast frame {m.last_frame}\t{m.n_objects} objects")


@app.command("delete")
def delete_map(
    map_id: Annotated[str, typer.Argument(help="The map to delete.")],
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask for confirmation.")] = False,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Nodes deleted per transaction.")] = 2000,
    force: Annotated[
        bool,
        typer.Option("--force", help="Delete even while a writer's lease is live (a worker you stopped)."),
    ] = False,
    keep_spool: Annotated[
        bool,
        typer.Option(
            "--keep-spool", help="Keep the map's ingest spool folder (frames not mapped, dead letter)."
        ),
    ] = False,
) -> None:
    """Delete a map: its frames, segments, objects, predicates and history (refused while a worker writes it),
    then its ingest spool folder (frames not mapped yet, dead letter, idempotency keys) unless --keep-spool."""
    from service.runtime import Runtime
    from service.spool import Spool, check_map_id

    check_map_id(map_id)
    if not yes:
        typer.confirm(f"delete map {map_id} with all its frames, objects, history and spool?", abort=True)
    with Runtime.open() as runtime:
        deleted = runtime.store().delete_map(map_id, batch=batch, force=force)
        spool = Spool(runtime.settings.api.spool_dir)
        spooled = None if keep_spool else spool.remove_map(map_id)
    in_store = deleted.existed or deleted.frames or deleted.segments or deleted.objects
    if in_store or spooled is None or not spooled.existed:
        typer.echo(deleted.summary())
    if spooled is not None and spooled.existed:
        typer.echo(spooled.summary())
    if not in_store and (spooled is None or not spooled.existed):
        raise typer.Exit(1)
