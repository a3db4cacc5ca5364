"""The API documentation pages work offline: every script, style and icon they load is served
by the app itself, and the pages carry no inline script (SPEC §4: OpenAPI at /docs)."""
from __future__ import annotations

import re
from urllib.parse import urlsplit

import pytest

ASSET_ATTR = re.compile(r'<(?:script|link)\b[^>]*?\b(?:src|href)="([^"]+)"')


def _assets(html: str) -> list[str]:
    return ASSET_ATTR.findall(html)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_page_loads_every_asset_from_the_app(client, page):
    r = client.get(page)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assets = _assets(r.text)
    assert any(a.endswith(".js") for a in assets), assets
    for url in assets:
        parts = urlsplit(url)
        assert not parts.scheme and not parts.netloc, f"{page} loads {url} from elsewhere"
        got = client.get(url)
        assert got.status_code == 200, url
        assert len(got.content) > 100, url
    # no inline script: a Content-Security-Policy without 'unsafe-inline' allows the page
    for script in re.findall(r"<script\b([^>]*)>(.*?)</script>", r.text, flags=re.S):
        attrs, body = script
        assert "src=" in attrs and not body.strip()


def test_swagger_ui_is_pointed_at_this_apps_openapi_document(client):
    html = client.get("/docs").text
    assert 'data-openapi="/openapi.json"' in html
    init = client.get("/docs/assets/swagger-init.js")
    assert init.status_code == 200
    assert "javascript" in init.headers["content-type"]
    assert "validatorUrl: null" in init.text  # the validator badge would call out
    doc = client.get("/openapi.json").json()
    assert "/api/chapters" in doc["paths"]


def test_docs_assets_have_script_and_style_types(client):
    assert client.get("/docs/assets/swagger-ui-bundle.js").headers["content-type"].startswith(
        "text/javascript")
    assert client.get("/docs/assets/swagger-ui.css").headers["content-type"].startswith("text/css")


def test_an_unknown_docs_asset_is_a_clear_404(client):
    r = client.get("/docs/assets/../../server/app.py")
    assert r.status_code == 404
    r = client.get("/docs/assets/nothing.js")
    assert r.status_code == 404
    assert "documentation asset" in r.json()["detail"]
