"""The MCP tools share the API's code: same schema, same guard, same ranking, same object detail."""

from __future__ import annotations

import asyncio

import pytest
from mcp.server.mcpserver.exceptions import ToolError

from service.config import Settings
from service.mcp_server import AgentTools, build_server
from service.runtime import Runtime
from tests.api.conftest import FakeTextEncoder


@pytest.fixture
def tools(driver) -> AgentTools:
    return AgentTools(Runtime(Settings(), driver, text_encoder_factory=lambda n: FakeTextEncoder()))


def test_tools_answer_like_the_api(tools, seeded) -> None:
    schema = tools.get_schema()
    assert {lab["label"] for lab in schema["labels"]} >= {"Map", "Frame", "Segment", "Object"}
    rows = tools.read_cypher(
        "MATCH (o:Object {map_id: $m}) WHERE o.retired_frame IS NULL RETURN o.id AS id ORDER BY id",
        {"m": seeded.map_id},
    )
    assert [r[0] for r in rows["rows"]] == sorted([seeded.mug, seeded.table, seeded.chair, seeded.lamp])
    hits = tools.text_query(seeded.map_id, "a mug", top_k=1)["hits"]
    assert hits[0]["object"]["id"] == seeded.mug
    obj = tools.get_object(seeded.mug)
    assert obj["merged_from"] == [{"object_id": seeded.mug_dup, "frame": 2}]


def test_server_registers_tools_and_reports_refusals(tools, seeded) -> None:
    server = build_server(tools)

    async def run() -> tuple[list[str], object, object]:
        listed = sorted(t.name for t in await server.list_tools())
        ok = await server.call_tool("get_object", {"object_id": seeded.table})
        with pytest.raises(ToolError) as info:
            await server.call_tool("read_cypher", {"query": "MATCH (n) DETACH DELETE n"})
        return listed, ok, info.value

    listed, ok, refused = asyncio.run(run())
    assert listed == ["get_object", "get_schema", "read_cypher", "text_query"]
    assert seeded.table in str(ok)
    assert "QueryRefused: DETACH is refused" in str(refused)


def test_text_query_loads_the_encoder_with_the_configured_model_settings(driver, map_id, monkeypatch) -> None:
    """A MaskCLIP map needs the CLIP checkpoint of the settings; the MCP tools get it from the runtime."""
    from service.config import ModelSettings
    from service.pipeline import encoders
    from tests.api.conftest import seed_map

    seeded = seed_map(driver, map_id, encoder="maskclip-vitb16")
    real = encoders.text_encoder_for
    seen: list[dict[str, object]] = []

    def loader(name: str, **options: object) -> object:
        seen.append(options)
        if "model_path" not in options:
            return real(name, **options)  # the real loader refuses: no checkpoint configured
        return FakeTextEncoder(name=name)

    monkeypatch.setattr(encoders, "text_encoder_for", loader)
    with pytest.raises(Exception, match="model_path"):
        AgentTools(Runtime(Settings(), driver)).text_query(map_id, "a mug", top_k=1)
    settings = Settings(models=ModelSettings(clip_path="/models/clip", device="cpu"))
    hits = AgentTools(Runtime(settings, driver)).text_query(map_id, "a mug", top_k=1)["hits"]
    assert [h["object"]["id"] for h in hits] == [seeded.mug]
    assert seen[-1] == {"model_path": "/models/clip", "device": "cpu"}
