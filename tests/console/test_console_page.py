"""The operator console in headless Chromium, against the API on a real port and a map with history.

Every test's page holds only a read-role key (the API runs with closed reads), and the ``console`` fixture
fails a test whose page logged a console error or asked another host for anything.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.console.conftest import ConsoleMap, LiveServer, Watched, artifacts_dir

pytestmark = pytest.mark.neo4j

READ_POSTS = ("/cypher", "/query/similarity")
"""The only POSTs the page may send: read-only Cypher and the text query."""


def _canvas(w: Watched, repo_root: Path, name: str) -> np.ndarray:
    """A screenshot of the 3D view (saved as a test artefact), as an RGB array."""
    w.page.wait_for_timeout(150)  # the view renders on the next animation frame
    png = w.page.get_by_test_id("canvas").screenshot(path=str(artifacts_dir(repo_root) / f"{name}.png"))
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _coloured(img: np.ndarray) -> int:
    """Pixels of a saturated colour: objects' points and boxes (the background and the grid are grey)."""
    rgb = img.astype(np.int16)
    return int(np.count_nonzero(rgb.max(-1) - rgb.min(-1) > 60))


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(a.astype(np.int16) - b.astype(np.int16)).max(-1) > 30))


def _at_frame(w: Watched, idx: int) -> None:
    w.page.get_by_test_id("timeline").fill(str(idx))
    w.page.wait_for_selector(f"body[data-frame='{idx}']")


def test_page_loads_draws_the_map_and_asks_only_its_own_host(
    console: Watched, console_map: ConsoleMap, repo_root: Path
) -> None:
    console.open(f"/console?map={console_map.map_id}")
    img = _canvas(console, repo_root, "map-now")
    assert _coloured(img) > 2000, "the canvas shows no object"
    hud = console.page.get_by_test_id("hud").inner_text()
    assert hud.startswith("4 objects") and "2 relations" in hud
    assert console.page.get_by_test_id("frame-label").inner_text().startswith("frame 2 of 2 (now)")
    assert console.page.locator("#live-frame").inner_text() == "2"
    own = [u for _, u in console.requests]
    assert any(u.endswith("/console/assets/build/console.js") for u in own)
    # The console fixture checks, after the test, that nothing was logged as an error and no host but the
    # API's was asked.


def test_home_links_the_console_and_the_picker_opens_a_map(console: Watched, console_map: ConsoleMap) -> None:
    page = console.page
    page.goto(console.base + "/")
    page.get_by_role("link", name="Operator console").click()
    page.wait_for_selector("body[data-ready=true]")
    page.get_by_test_id("map-picker").get_by_role("link", name=console_map.map_id, exact=True).click()
    page.wait_for_selector("body[data-frame='2']")
    assert page.url.endswith(f"/console?map={console_map.map_id}")


def test_timeline_redraws_the_map_as_of_a_frame_and_lists_its_changes(
    console: Watched, console_map: ConsoleMap, repo_root: Path
) -> None:
    m = console_map
    console.open(f"/console?map={m.map_id}")
    _at_frame(console, 0)
    first = _canvas(console, repo_root, "timeline-frame0")
    changes = console.page.get_by_test_id("timeline-changes")
    # Ids of the open map are listed without its prefix; each one carries the full id to open the object.
    assert changes.locator("[data-change=created]").inner_text() == "created 2 O0, O1"
    assert (
        changes.locator("[data-change=predicates_added]").inner_text()
        == "relations added 1 O1 standing_on O0"
    )
    assert console.page.get_by_test_id("hud").inner_text().startswith("2 objects")

    _at_frame(console, 2)
    last = _canvas(console, repo_root, "timeline-frame2")
    assert changes.locator("[data-change=created]").inner_text() == "created 1 O4"
    assert changes.locator("[data-change=merged]").inner_text() == "merged 1 O3 → O1"
    assert changes.locator(f"[data-object='{m.lamp}']").count() == 1  # the full id, to open it
    assert console.page.get_by_test_id("hud").inner_text().startswith("4 objects")
    assert _changed(first, last) > 0.01, "moving the timeline did not change the drawing"


def test_text_query_recolours_the_objects_and_lists_the_hits(
    console: Watched, console_map: ConsoleMap, repo_root: Path
) -> None:
    console.open(f"/console?map={console_map.map_id}")
    before = _canvas(console, repo_root, "before-query")
    console.page.get_by_test_id("text-query").fill("a mug")
    console.page.get_by_test_id("text-query-run").click()
    hits = console.page.get_by_test_id("text-hits").locator("li")
    hits.first.wait_for()
    ids = [hits.nth(i).get_attribute("data-object") for i in range(hits.count())]
    assert ids[0] == console_map.mug and set(ids) == {
        console_map.mug,
        console_map.table,
        console_map.chair,
        console_map.lamp,
    }
    assert hits.first.locator(f"img[data-thumbnail='{console_map.mug}']").count() == 1  # its best view
    after = _canvas(console, repo_root, "text-query-mug")
    assert _changed(before, after) > 0.01, "the text query did not recolour the map"


def test_clicking_an_object_opens_its_detail_with_relations_and_lineage(
    console: Watched, console_map: ConsoleMap, repo_root: Path
) -> None:
    m = console_map
    console.open(f"/console?map={m.map_id}")
    at: dict[str, float] = console.page.evaluate(f"window.ssgConsole.view.screenPosition({m.mug!r})")
    console.page.mouse.click(at["x"], at["y"])
    detail = console.page.get_by_test_id("object-detail")
    detail.get_by_test_id("detail-id").filter(has_text=m.mug).wait_for()
    text = detail.inner_text()
    assert "standing_on →\tO0" in text
    assert "lineage: 3 observations" in text  # its own two and the absorbed mug's one
    assert "frame 2: O3 merged into O1" in text
    thumb = detail.locator("img.thumb")
    thumb.wait_for()
    assert thumb.evaluate("img => img.complete && img.naturalWidth") > 0
    console.page.screenshot(path=str(artifacts_dir(repo_root) / "object-detail.png"))


def test_cypher_box_shows_the_rows_as_a_table_with_the_schema_at_hand(
    console: Watched, console_map: ConsoleMap
) -> None:
    console.open(f"/console?map={console_map.map_id}")
    box = console.page.get_by_test_id("cypher")
    box.fill("MATCH (o:Object {map_id: $map_id}) RETURN o.id AS id, o.n_obs AS n ORDER BY id")
    console.page.get_by_test_id("cypher-run").click()
    table = console.page.get_by_test_id("cypher-table")
    table.wait_for()
    assert table.locator("th").all_inner_texts() == ["id", "n"]
    rows = table.locator("tr").all_inner_texts()[1:]
    assert len(rows) == 5 and rows[0].split("\t") == [console_map.table, "1"]
    console.page.get_by_test_id("schema").locator("summary").click()
    console.page.locator("#schema-body .example").first.wait_for()
    assert ":Object" in console.page.get_by_test_id("schema").inner_text()


def test_no_write_action_is_offered(
    console: Watched, console_map: ConsoleMap, console_server: LiveServer
) -> None:
    """The page sends only GETs and the two read POSTs, and has no control that could write."""
    page = console.page
    console.open(f"/console?map={console_map.map_id}")
    page.get_by_test_id("text-query").fill("a chair")
    page.get_by_test_id("text-query-run").click()
    page.get_by_test_id("text-hits").locator("li").first.wait_for()
    page.get_by_test_id("cypher-run").click()
    page.get_by_test_id("cypher-table").wait_for()
    _at_frame(console, 1)
    writes = [
        (m, u) for m, u in console.requests if m != "GET" and not any(u.endswith(p) for p in READ_POSTS)
    ]
    assert writes == []
    labels = " ".join(page.locator("button, a, input[type=submit]").all_inner_texts()).lower()
    for word in ("upload", "ingest", "delete", "revoke", "key add", "frames/"):
        assert word not in labels
    forms: list[Any] = page.locator("form[action]").all()
    assert forms == []
