"""The MCP tools through the official ``mcp`` client: the HTTP API's reads, typed outputs, described inputs."""

from __future__ import annotations

import asyncio
import json
import os
import sys
from typing import Any

import pytest
from mcp import Client

from service import __version__
from service.config import Settings
from service.mcp_server import AgentTools, build_server
from service.runtime import Runtime
from tests.api.conftest import FakeTextEncoder

TOOLS = [
    "frame_changes",
    "get_full_schema",
    "get_map",
    "get_object",
    "get_schema",
    "label_objects",
    "list_maps",
    "list_objects",
    "object_lineage",
    "read_cypher",
    "text_query",
]


@pytest.fixture
def encoder() -> FakeTextEncoder:
    return FakeTextEncoder()


@pytest.fixture
def tools(driver, encoder) -> AgentTools:
    return AgentTools(Runtime(Settings(), driver, text_encoder_factory=lambda n: encoder))


def _session(tools: AgentTools, calls: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """Connect the official client to the server in-process, list the tools and run ``calls``."""

    async def run() -> dict[str, Any]:
        async with Client(build_server(tools)) as client:
            listed = (await client.list_tools()).tools
            results = [await client.call_tool(name, args) for name, args in calls]
            return {"info": client.server_info, "tools": listed, "results": results}

    return asyncio.run(run())


def test_tools_are_listed_with_described_inputs_and_typed_outputs(tools, seeded) -> None:
    out = _session(tools, [])
    assert out["info"].name == "ssg-scene-graph" and out["info"].version == __version__
    listed = {t.name: t for t in out["tools"]}
    assert sorted(listed) == TOOLS
    for t in listed.values():
        assert t.description and t.annotations.read_only_hint
        props = t.input_schema.get("properties", {})
        undescribed = [k for k, v in props.items() if not v.get("description")]
        assert undescribed == [], (t.name, undescribed)
        assert t.output_schema is not None and t.output_schema.get("type") == "object", t.name
    assert "ObjectPublic" in json.dumps(listed["list_objects"].output_schema)
    assert "(1 + cos) / 2" in listed["read_cypher"].input_schema["properties"]["embed"]["description"]


def test_tools_answer_like_the_api(tools, seeded) -> None:
    m = seeded.map_id
    calls = [
        ("list_maps", {}),
        ("get_map", {"map_id": m}),
        ("list_objects", {"map_id": m}),
        ("list_objects", {"map_id": m, "as_of": 1}),
        ("list_objects", {"map_id": m, "near": [1.0, 0.0, 0.6], "radius": 0.5}),
        ("get_object", {"object_id": seeded.mug}),
        ("text_query", {"map_id": m, "text": "a mug", "top_k": 1}),
        ("label_objects", {"map_id": m, "labels": ["table", "mug", "lamp", "chair"]}),
        (
            "read_cypher",
            {
                "query": "MATCH (o:Object {map_id: $map_id}) WHERE o.retired_frame IS NULL "
                "RETURN o.id, vector.similarity.cosine(o.embedding, $q) AS s ORDER BY s DESC LIMIT 1",
                "params": {"map_id": m},
                "embed": {"q": "a red mug"},
            },
        ),
        ("frame_changes", {"map_id": m, "frame_idx": 2}),
        ("object_lineage", {"object_id": seeded.mug}),
        ("get_schema", {}),
        ("get_full_schema", {}),
    ]
    results = _session(tools, calls)["results"]
    assert not any(r.is_error for r in results), [r.content for r in results if r.is_error]
    s = [r.structured_content for r in results]
    assert m in [x["map_id"] for x in s[0]["maps"]]
    assert s[1]["map_id"] == m and s[1]["n_objects"] == 4
    assert [o["id"] for o in s[2]["objects"]] == [seeded.mug, seeded.table, seeded.chair, seeded.lamp]
    assert s[2]["objects"][0]["label"] == "mug" and s[2]["objects"][0]["kind"] == "object"
    assert {o["id"] for o in s[3]["objects"]} == {seeded.mug, seeded.table, seeded.chair, seeded.mug_dup}
    assert [o["id"] for o in s[4]["objects"]] == [seeded.table, seeded.mug]
    assert s[5]["merged_from"] == [{"object_id": seeded.mug_dup, "frame": 2}] and s[5]["label"] == "mug"
    assert s[6]["hits"][0]["object"]["id"] == seeded.mug
    assert {x["object_id"]: x["label"] for x in s[7]["objects"]}[seeded.table] == "table"
    assert s[8]["rows"][0][0] == seeded.mug and s[8]["rows"][0][1] == pytest.approx(1.0, abs=1e-5)
    assert s[9]["created"] == [seeded.lamp] and s[9]["merged"] == [
        {"absorbed": seeded.mug_dup, "into": seeded.mug}
    ]
    assert [o["frame_idx"] for o in s[10]["observations"]] == [0, 1, 2]
    assert s[11]["form"] == "compact" and s[12]["form"] == "full"


def test_refusals_are_tool_errors_with_the_reason(tools, seeded) -> None:
    calls = [
        ("read_cypher", {"query": "MATCH (n) DETACH DELETE n"}),
        ("get_object", {"object_id": f"{seeded.map_id}:O99"}),
        ("list_objects", {"map_id": seeded.map_id, "near": [0.0, 0.0, 0.0]}),
        ("list_objects", {"map_id": seeded.map_id, "near": [0.0, 0.0]}),
    ]
    results = _session(tools, calls)["results"]
    assert all(r.is_error for r in results)
    texts = [r.content[0].text for r in results]
    assert "QueryRefused: DETACH is refused" in texts[0]
    assert "NotFound" in texts[1]
    assert "near and radius go together" in texts[2]
    assert "near" in texts[3]  # the input schema's length bound


def test_warm_loads_the_text_encoder_of_every_map(driver, seeded) -> None:
    loaded: dict[str, FakeTextEncoder] = {}
    runtime = Runtime(
        Settings(), driver, text_encoder_factory=lambda n: loaded.setdefault(n, FakeTextEncoder(n))
    )
    warmed = AgentTools(runtime).warm()
    assert "test-encoder" in warmed and warmed == sorted(loaded)
    assert all(enc.calls == 1 for enc in loaded.values())  # loaded and run once, before any query


def test_ssg_mcp_over_stdio_reports_its_version_and_tools(neo4j_server, seeded) -> None:
    """The real command, `ssg mcp`, as a subprocess driven by the client over stdio."""
    from mcp import StdioServerParameters

    uri, auth = neo4j_server
    env = {**os.environ, "NEO4J_URI": uri, "PYTHONPATH": os.getcwd()}
    if auth is not None:
        env["NEO4J_PASSWORD"] = auth[1]
    params = StdioServerParameters(command=sys.executable, args=["-m", "service.cli", "mcp"], env=env)

    async def run() -> tuple[Any, list[str], Any]:
        async with Client(params, read_timeout_seconds=120) as client:
            names = sorted(t.name for t in (await client.list_tools()).tools)
            got = await client.call_tool("get_map", {"map_id": seeded.map_id})
            return client.server_info, names, got

    info, names, got = asyncio.run(run())
    assert info.version == __version__ and names == TOOLS
    assert got.structured_content["map_id"] == seeded.map_id
