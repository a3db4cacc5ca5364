"""Whose address a limit counts: a class behind one NAT address is not throttled by the
per-address grading limits (they are settings), and behind a load balancer the client's
address comes from X-Forwarded-For only when the balancer is a trusted proxy."""
from __future__ import annotations

import httpx
import pytest
from fastapi.testclient import TestClient

from server.settings import Settings
from tests.labs.live_server import LiveServer


def test_a_class_of_300_behind_one_address_is_admitted_by_default():
    from server.labs.service import LabService
    settings = Settings()
    service = LabService(per_address=settings.grading_per_address,
                         address_seconds=settings.grading_address_seconds, max_waiting=400)
    admitted = [service.admit(f"student-{i}", "203.0.113.1") for i in range(300)]
    # each may spend their own whole grading budget within the address's
    assert settings.grading_address_seconds >= 300 * service.student_seconds
    for a in admitted:
        a.release()
    service.shutdown()


def test_grading_limits_per_address_come_from_the_settings(app_factory, tmp_path):
    from server.routers.labs import lab_service_of
    app = app_factory(grading_per_address=3, grading_address_seconds=45.0)
    with TestClient(app):
        service = lab_service_of(app)
        assert (service.per_address, service.address_seconds) == (3, 45.0)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("trusted", [False, True])
def test_forwarded_for_names_the_client_only_behind_a_trusted_proxy(tmp_path, trusted):
    # one registration a minute per address makes the address the server saw observable
    args = ("--forwarded-allow-ips", "127.0.0.1") if trusted else ()
    server = LiveServer(tmp_path, *args, env={"LECTURE_REGISTER_LIMIT": "1/minute"}).wait_up()
    try:
        def register(forwarded: str) -> int:
            return httpx.post(f"{server.base}/api/students", json={"name": "N"},
                              headers={"X-Forwarded-For": forwarded}, timeout=10).status_code

        first, other, again = (register("198.51.100.1"), register("198.51.100.2"),
                               register("198.51.100.1"))
    finally:
        server.stop()
    assert first == 201 and again == 429
    # trusted: two clients behind the proxy; untrusted: the header is ignored, one address
    assert other == (201 if trusted else 429)
