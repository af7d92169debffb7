"""``/docs`` and ``/redoc`` in headless Chromium without internet: assets from the package, pages not blank.

The ``console`` fixture fails a test whose page logged a console error or asked another host for anything
(FastAPI's stock pages ask a CDN for Swagger UI and ReDoc, and stay white offline).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.console.conftest import Watched, artifacts_dir

pytestmark = pytest.mark.neo4j


def test_swagger_ui_renders_from_local_assets_with_an_authorize_button(
    console: Watched, repo_root: Path
) -> None:
    console.page.goto(console.base + "/docs")
    console.page.locator(".opblock-summary-path", has_text="/maps/{map_id}/objects").first.wait_for()
    assert console.page.locator("button.authorize").count() == 1  # the API-key security scheme
    assert console.page.locator(".opblock").count() >= 20
    console.page.screenshot(path=str(artifacts_dir(repo_root) / "docs-swagger.png"))
    own = [u for _, u in console.requests]
    assert any(u.endswith("/docs/assets/swagger-ui-bundle.js") for u in own)
    assert any(u.endswith("/openapi.json") for u in own)


def test_redoc_renders_from_local_assets(console: Watched, repo_root: Path) -> None:
    console.page.goto(console.base + "/redoc")
    console.page.get_by_text("Scene-graph semantic mapping API").first.wait_for()
    console.page.locator("h2", has_text="Run one read-only Cypher query").first.wait_for()
    console.page.screenshot(path=str(artifacts_dir(repo_root) / "docs-redoc.png"))
    assert any(u.endswith("/docs/assets/redoc.standalone.js") for _, u in console.requests)
