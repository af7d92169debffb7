"""The ``ssg`` command line. Each sub-command lives in its own module and imports heavy libraries lazily."""

from __future__ import annotations

import os

# Before numpy loads: OpenBLAS would run the mapper's small matrix products on every core and spin between
# calls (the mapper's CPU time doubled for the same wall time, measured on 2 cores), taking the core Neo4j
# needs. One thread unless the environment says otherwise.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer

from service.cli import api as api_cli
from service.cli import demo as demo_cli
from service.cli import drain as drain_cli
from service.cli import eval as eval_cli
from service.cli import inspect as inspect_cli
from service.cli import map as map_cli
from service.cli import maps as maps_cli
from service.cli import neo4j as neo4j_cli
from service.cli import pipeline as pipeline_cli
from service.cli import sim as sim_cli
from service.cli.bench_api import bench_api
from service.cli.bench_console import bench_console
from service.cli.bench_encoders import bench_encoders
from service.cli.bench_fleet import bench_fleet
from service.cli.bench_history import bench_history
from service.cli.bench_mapping import bench_mapping
from service.cli.bench_pipeline import bench_pipeline
from service.cli.bench_predicates import bench_predicates
from service.cli.bench_queries import bench_queries
from service.cli.bench_store import bench_store
from service.cli.bench_worker import bench_worker
from service.cli.train_predicates import train_predicates

app = typer.Typer(
    name="ssg",
    help="Scene-graph-backed open-set semantic mapping: map RGB-D sequences into Neo4j and query them.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.add_typer(neo4j_cli.app, name="neo4j")
app.add_typer(maps_cli.app, name="maps")
bench_app = typer.Typer(
    help="Benchmarks: each prints a table and, with --json PATH, writes its figures.", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")
train_app = typer.Typer(help="Training of learned models on generated scenes.", no_args_is_help=True)
app.add_typer(train_app, name="train")
train_app.command("predicates")(train_predicates)
bench_app.command("store")(bench_store)
bench_app.command("mapping")(bench_mapping)
bench_app.command("api")(bench_api)
bench_app.command("pipeline")(bench_pipeline)
bench_app.command("encoders")(bench_encoders)
bench_app.command("predicates")(bench_predicates)
bench_app.command("console")(bench_console)
bench_app.command("queries")(bench_queries)
bench_app.command("history")(bench_history)
bench_app.command("worker")(bench_worker)
bench_app.command("fleet")(bench_fleet)
app.command(name="demo")(demo_cli.demo)
app.command(name="sim")(sim_cli.sim)
app.command(name="inspect")(inspect_cli.inspect)
app.command(name="eval")(eval_cli.eval_map)
app.command(name="map")(map_cli.map_command)
app.command(name="drain")(drain_cli.drain_command)
app.command(name="pipeline")(pipeline_cli.pipeline)
app.command(name="api")(api_cli.api_command)
app.command(name="mcp")(api_cli.mcp_command)
app.add_typer(api_cli.keys_app, name="keys")


def main() -> None:
    """Entry point of the ``ssg`` console script; domain errors end with their message, not a traceback."""
    from service.errors import SSGError

    try:
        app()
    except SSGError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise SystemExit(2) from exc
