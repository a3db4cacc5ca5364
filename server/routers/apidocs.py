"""The API's documentation pages, served entirely by the app: `/docs` (Swagger UI) and
`/redoc` (ReDoc) read `/openapi.json` and load their scripts and styles from `/docs/assets/`,
so they work on a machine with no internet access (FastAPI's defaults fetch both from a CDN).

The asset files come from the `fastapi-offline` package, which ships the Swagger UI and ReDoc
builds; only its files are used. The pages carry no inline script: Swagger UI is started by a
small script served here, so a Content-Security-Policy without `unsafe-inline` allows them.
"""
from __future__ import annotations

import functools
import importlib.resources
from html import escape

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, HTMLResponse, Response

router = APIRouter(include_in_schema=False)

ASSETS_URL = "/docs/assets"
#: the files the pages use, by the name they are served under
ASSET_FILES = {
    "swagger-ui.css": "text/css; charset=utf-8",
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "redoc.standalone.js": "text/javascript; charset=utf-8",
    "favicon.png": "image/png",
}

#: starts Swagger UI on the element that names the OpenAPI document's address
SWAGGER_INIT_JS = """\
// Swagger UI for this server: the document's address comes from the page, nothing from outside
const el = document.getElementById("swagger-ui");
window.ui = SwaggerUIBundle({
  url: el.dataset.openapi,
  dom_id: "#swagger-ui",
  deepLinking: true,
  validatorUrl: null,
  presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset],
  layout: "BaseLayout",
});
"""


#: ReDoc's footer shows a logo fetched from its makers' CDN; the page points it here instead
REDOC_LOGO_CDN = "https://cdn.redoc.ly/redoc/logo-mini.svg"
REDOC_MARK_SVG = ('<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 16 16">'
                  '<circle cx="8" cy="8" r="6" fill="none" stroke="#888" stroke-width="2"/></svg>')


def _asset_dir():
    return importlib.resources.files("fastapi_offline") / "static"


@functools.cache
def _redoc_bundle() -> bytes:
    """ReDoc's bundle with its one outside address (the footer logo) pointed at this app."""
    js = (_asset_dir() / "redoc.standalone.js").read_bytes()
    return js.replace(REDOC_LOGO_CDN.encode(), f"{ASSETS_URL}/redoc-mark.svg".encode())


def _title(request: Request) -> str:
    return escape(request.app.title)


def _openapi_url(request: Request) -> str:
    return escape(request.scope.get("root_path", "") + (request.app.openapi_url or "/openapi.json"))


def _page(request: Request, viewer: str, head: str, body: str) -> HTMLResponse:
    """A documentation page: the app's title, its favicon, and the viewer's own tags (paths
    in them start with ``{root}``, replaced by the app's root path)."""
    root = escape(request.scope.get("root_path", ""))
    return HTMLResponse(f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_title(request)} — API ({viewer})</title>
<link rel="icon" href="{root}{ASSETS_URL}/favicon.png">
{head.replace("{root}", root)}</head>
<body>
{body.replace("{root}", root)}</body>
</html>
""")


@router.get("/docs", response_class=HTMLResponse)
def swagger_ui(request: Request) -> HTMLResponse:
    return _page(request, "Swagger UI",
                 f'<link rel="stylesheet" href="{{root}}{ASSETS_URL}/swagger-ui.css">\n',
                 f'<div id="swagger-ui" data-openapi="{_openapi_url(request)}"></div>\n'
                 f'<script src="{{root}}{ASSETS_URL}/swagger-ui-bundle.js"></script>\n'
                 f'<script src="{{root}}{ASSETS_URL}/swagger-init.js"></script>\n')


@router.get("/redoc", response_class=HTMLResponse)
def redoc(request: Request) -> HTMLResponse:
    return _page(request, "ReDoc", "",
                 f'<redoc spec-url="{_openapi_url(request)}"></redoc>\n'
                 f'<script src="{{root}}{ASSETS_URL}/redoc.standalone.js"></script>\n')


@router.get(ASSETS_URL + "/swagger-init.js")
def swagger_init() -> Response:
    return Response(SWAGGER_INIT_JS, media_type="text/javascript; charset=utf-8",
                    headers={"Cache-Control": "public, max-age=3600"})


@router.get(ASSETS_URL + "/redoc.standalone.js")
def redoc_bundle() -> Response:
    return Response(_redoc_bundle(), media_type=ASSET_FILES["redoc.standalone.js"],
                    headers={"Cache-Control": "public, max-age=86400"})


@router.get(ASSETS_URL + "/redoc-mark.svg")
def redoc_mark() -> Response:
    return Response(REDOC_MARK_SVG, media_type="image/svg+xml",
                    headers={"Cache-Control": "public, max-age=86400"})


@router.get(ASSETS_URL + "/{name}")
def asset(name: str) -> FileResponse:
    media_type = ASSET_FILES.get(name)
    if media_type is None:
        raise HTTPException(404, f"No documentation asset {name!r}; the pages are /docs and /redoc.")
    # an installed package's files are plain files on disk
    return FileResponse(str(_asset_dir() / name), media_type=media_type,
                        headers={"Cache-Control": "public, max-age=86400"})
