"""The API documentation renders in a browser with no network beyond the app itself."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.browser


@pytest.mark.parametrize("path,ready", [
    ("/docs", ".swagger-ui .info .title"),
    ("/redoc", "redoc h1"),
])
def test_docs_render_offline(browser, live_server, path, ready):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    outside: list[str] = []

    def only_the_app(route):
        if route.request.url.startswith(live_server):
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    context.route("**/*", only_the_app)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    # a Content-Security-Policy violation (inline script, eval) is reported on the console
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    try:
        page.goto(live_server + path)
        title = page.locator(ready).first
        title.wait_for(timeout=30_000)
        assert "Imitation Learning" in title.inner_text()
        if path == "/docs":
            page.locator(".opblock-summary-path", has_text="/api/chapters").first.wait_for()
    finally:
        context.close()
    assert not outside, f"{path} tried to reach {outside}"
    assert not errors, errors   # ReDoc's footer logo too is served by the app
