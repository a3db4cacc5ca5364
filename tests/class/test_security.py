"""Security of the class server (SPEC §8): headers, rate limits, body limits, text not HTML."""
from __future__ import annotations

import pytest

from server.ratelimit import MemoryRateLimiter, parse

PAGES = ["/", "/chapters/0", "/chapters/3", "/instructor", "/docs", "/api/chapters"]


@pytest.mark.parametrize("path", PAGES)
def test_every_response_carries_the_security_headers(client, path):
    r = client.get(path)
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["script-src"] == "'self'"            # no unsafe-inline, no eval
    assert directives["frame-ancestors"] == "'self'"
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "same-origin"
    assert r.headers["x-frame-options"] == "SAMEORIGIN"


@pytest.mark.parametrize("path", ["/", "/chapters/0", "/chapters/6", "/instructor"])
def test_pages_have_no_inline_script(client, path):
    import re
    html = client.get(path).text
    for tag in re.findall(r"<script\b[^>]*>", html):
        assert "src=" in tag, tag
    assert not re.search(r"\son[a-z]+\s*=", html), "inline event handler"
    assert "javascript:" not in html


def test_hundreds_of_registrations_a_second_from_one_address_get_429(make_client):
    import time
    c = make_client(register_limit="300/minute")       # the default: a burst of 300, 5 a second
    t0 = time.monotonic()
    codes = [c.post("/api/students", json={"name": f"bot{i}"}).status_code for i in range(400)]
    elapsed = time.monotonic() - t0
    assert codes[:300] == [201] * 300
    assert set(codes) == {201, 429}
    # beyond the burst only the refill (5 a second) gets through
    assert codes.count(201) <= 300 + 5 * elapsed + 1, (codes.count(201), elapsed)
    assert codes.count(429) >= 100 - 5 * elapsed - 1
    r = c.post("/api/students", json={"name": "one more"})
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
    assert "wait" in r.json()["detail"]


def test_quiz_answers_are_limited_per_student(make_client, join):
    c = make_client(quiz_limit="5/minute")
    ada, bob = join(c, "Ada"), join(c, "Bob")
    codes = [c.post("/api/quizzes/q0/answers", json={"choice": 0}, headers=ada["headers"]).status_code
             for _ in range(7)]
    assert codes == [200] * 5 + [429] * 2
    r = c.post("/api/quizzes/q0/answers", json={"choice": 0}, headers=ada["headers"])
    assert 1 <= int(r.headers["retry-after"]) <= 12
    # another student is not affected
    assert c.post("/api/quizzes/q0/answers", json={"choice": 0}, headers=bob["headers"]).status_code == 200


def test_token_bucket_refills_and_says_how_long_to_wait():
    now = [0.0]
    lim = MemoryRateLimiter("2/minute", clock=lambda: now[0])
    assert lim.hit("a") is None and lim.hit("a") is None
    wait = lim.hit("a")
    assert wait == pytest.approx(30.0)
    assert lim.hit("b") is None                      # keys are independent
    now[0] = 30.0
    assert lim.hit("a") is None and lim.hit("a") == pytest.approx(30.0)
    assert MemoryRateLimiter("0/minute").hit("x") is None     # off
    assert parse("10/second") == (10, 1.0)
    with pytest.raises(ValueError, match="30/minute"):
        parse("lots")


def test_every_body_is_capped_also_without_a_content_length(client, join):
    ada = join(client)

    def chunks():
        for _ in range(20):
            yield b"x" * 65536                    # 1.25 MiB, chunked: no Content-Length

    r = client.post("/api/quizzes/q0/answers", content=chunks(),
                    headers={**ada["headers"], "content-type": "application/json"})
    assert r.status_code == 413 and "KiB" in r.json()["detail"]
    r = client.post("/api/instructor/roster", content=chunks(),
                    headers={"Authorization": "Bearer instructor-secret-for-tests",
                             "content-type": "text/csv"})
    assert r.status_code == 413
    r = client.post("/api/students", content=b"{" + b" " * (2 << 20) + b"}",
                    headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert client.get("/healthz").status_code == 200


def test_names_are_text_in_every_server_rendered_page(client, join):
    evil = "<img src=x onerror=alert(1)>"
    ada = join(client, evil)
    for path in ("/", "/chapters/0", "/instructor"):
        assert "<img src=x" not in client.get(path, headers=ada["headers"]).text
    assert client.get("/api/me", headers=ada["headers"]).json()["name"] == evil
