"""Class mode (SPEC §8): the join code, roster import with personal links."""
from __future__ import annotations

from urllib.parse import parse_qs, urlparse

from server.db import Student

ROSTER = "name,email\r\nAda Lovelace,ada@example.org\r\nAlan Turing,alan@example.org\r\n"


def post_roster(client, text, headers, kind="text/csv"):
    return client.post("/api/instructor/roster", content=text.encode("utf-8"),
                       headers={**headers, "Content-Type": kind})


def code_of(link: str) -> str:
    return parse_qs(urlparse(link).query)["join"][0]


def count_students(client) -> int:
    with client.app.state.db.session() as s:
        return s.query(Student).count()


def test_class_mode_join_with_and_without_the_code(make_client, instructor, join):
    c = make_client(class_mode=True)
    code = c.get("/api/instructor/join-code", headers=instructor).json()["join_code"]
    r = c.post("/api/students", json={"name": "Eve"})
    assert r.status_code == 403 and "join code" in r.json()["detail"]
    assert c.post("/api/students", json={"name": "Eve", "join_code": "wrong"}).status_code == 403
    ann = join(c, "Ann", join_code=code)
    assert c.get("/api/me", headers=ann["headers"]).json()["name"] == "Ann"
    assert count_students(c) == 1


def test_roster_import_gives_personal_links_that_sign_in(make_client, instructor):
    c = make_client(class_mode=True)
    r = post_roster(c, ROSTER, instructor)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["created"] == 2 and body["existing"] == 0
    ada = body["students"][0]
    assert ada["name"] == "Ada Lovelace" and ada["email"] == "ada@example.org"
    assert urlparse(ada["join_link"]).path == "/" and code_of(ada["join_link"]) == ada["join_code"]
    # the personal code signs in as that roster student, also in class mode
    r = c.post("/api/students", json={"name": "whatever", "join_code": ada["join_code"]})
    assert r.status_code == 201
    me = c.get("/api/me", headers={"Authorization": f"Bearer {r.json()['token']}"}).json()
    assert me["id"] == ada["id"] and me["name"] == "Ada Lovelace" and me["email"] == "ada@example.org"
    assert count_students(c) == 2
    # the roster shows who has joined
    roster = {s["id"]: s for s in c.get("/api/instructor/students", headers=instructor).json()["students"]}
    assert roster[ada["id"]]["joined"] and not roster[body["students"][1]["id"]]["joined"]
    # opening the link again (another device) signs in again; the older token stops working
    again = c.post("/api/students", json={"name": "x", "join_code": ada["join_code"]}).json()
    assert again["id"] == ada["id"]
    assert c.get("/api/me", headers={"Authorization": f"Bearer {r.json()['token']}"}).status_code == 401


def test_reimport_does_not_duplicate(client, instructor):
    first = post_roster(client, ROSTER, instructor).json()
    more = ROSTER + "Grace Hopper,grace@example.org\r\n"
    again = post_roster(client, more.replace("ada@example.org", "ADA@Example.org"), instructor).json()
    assert again["created"] == 1 and again["existing"] == 2
    assert count_students(client) == 3
    by_email = {s["email"].lower(): s for s in again["students"]}
    assert by_email["ada@example.org"]["id"] == first["students"][0]["id"]
    assert by_email["ada@example.org"]["join_link"] is None        # the sent link stays valid
    r = client.post("/api/students", json={"name": "a", "join_code": first["students"][0]["join_code"]})
    assert r.json()["id"] == first["students"][0]["id"]


def test_bad_csv_is_refused_by_line_and_nothing_is_imported(client, instructor):
    bad = ("name,email\n"
           "Ada Lovelace,ada@example.org\n"
           "No Email,\n"
           "\n"
           "Too,many,columns\n"
           "Alan Turing,alan@example.org\n"
           "Alan Again,ALAN@example.org\n"
           ",nobody@example.org\n")
    r = post_roster(client, bad, instructor)
    assert r.status_code == 422
    body = r.json()
    assert [e["line"] for e in body["errors"]] == [3, 5, 7, 8]
    assert "line 3" in body["detail"] and "Nothing was imported" in body["detail"]
    assert "line 2" in body["errors"][2]["message"] or "already" in body["errors"][2]["message"]
    assert count_students(client) == 0
    assert post_roster(client, ROSTER, instructor, kind="application/json").status_code == 415
    assert post_roster(client, "", instructor).status_code == 422
    r = client.post("/api/instructor/roster", content=b"\xff\xfe bad",
                    headers={**instructor, "Content-Type": "text/csv"})
    assert r.status_code == 422 and "UTF-8" in r.json()["detail"]
    assert count_students(client) == 0


def test_a_link_can_be_reissued(client, instructor):
    ada = post_roster(client, ROSTER, instructor).json()["students"][0]
    r = client.post(f"/api/instructor/students/{ada['id']}/join-link", headers=instructor)
    assert r.status_code == 200
    new = r.json()["join_code"]
    assert client.post("/api/students", json={"name": "a", "join_code": new}).json()["id"] == ada["id"]
    # the old code is now just an unknown code: in self-study mode that makes a new student
    other = client.post("/api/students", json={"name": "b", "join_code": ada["join_code"]}).json()
    assert other["id"] != ada["id"]
    assert client.post("/api/instructor/students/nope/join-link", headers=instructor).status_code == 404


def test_front_page_serves_a_join_link(client):
    r = client.get("/?join=abc")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
