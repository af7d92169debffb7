"""``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) served with their assets from the package, so they work offline.

FastAPI's own pages load their scripts and styles from a CDN, so on a robot without internet they stay blank.
Here the assets come from npm with the console's (``swagger-ui-dist`` and ``redoc`` in
``service/api/console/package.json``, copied by its ``build.mjs`` into ``static/build/docs/``, git-ignored),
and the pages are FastAPI's (``get_swagger_ui_html``, ``get_redoc_html``) pointed at them, as FastAPI documents
for self-hosting. Like ``/openapi.json`` they are open on every bind: they hold no map data.
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from service.api.console.routes import STATIC

DOCS_ASSETS = STATIC / "build" / "docs"
"""Swagger UI's and ReDoc's files, copied from node_modules by the console's build."""
ASSETS_URL = "/docs/assets"


def install(app: FastAPI) -> None:
    """Serve ``/docs``, its OAuth2 redirect, ``/redoc`` and their assets (the app is built with docs off)."""
    app.mount(ASSETS_URL, StaticFiles(directory=DOCS_ASSETS, check_dir=False), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"
    title = app.title

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{title} - Swagger UI",
            oauth2_redirect_url="/docs/oauth2-redirect",
            swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS_URL}/favicon-32x32.png",
            swagger_ui_parameters={"persistAuthorization": True},
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=openapi_url,
            title=f"{title} - ReDoc",
            redoc_js_url=f"{ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{ASSETS_URL}/favicon-32x32.png",
            with_google_fonts=False,
        )
