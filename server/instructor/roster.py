"""Roster import: a CSV of ``name,email`` becomes students, each with a personal join code.

Every row is checked first; one bad row refuses the whole file (nothing half-imported), with
each problem given by its line number. A student already imported (same e-mail, any case)
is reported as existing and is not duplicated.
"""
from __future__ import annotations

import csv
import io
import re
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..auth import hash_token, new_token
from ..db import Student

MAX_ROWS = 5000
EMAIL = re.compile(r"^[^@\s,;<>\"']+@[^@\s,;<>\"']+\.[^@\s,;<>\"']+$")


@dataclass
class RowError:
    line: int
    message: str


class RosterInvalid(Exception):
    def __init__(self, errors: list[RowError]):
        super().__init__(f"{len(errors)} bad rows")
        self.errors = errors


@dataclass
class Imported:
    student: Student
    code: str | None
    created: bool


def new_join_code() -> str:
    """A personal join code: 128 random bits, URL-safe (stored only as a hash)."""
    return secrets.token_urlsafe(16)


def parse(text: str) -> list[tuple[int, str, str]]:
    """Rows ``(line, name, email)``; raises :class:`RosterInvalid` listing every bad row."""
    errors: list[RowError] = []
    rows: list[tuple[int, str, str]] = []
    seen: dict[str, int] = {}
    reader = csv.reader(io.StringIO(text.lstrip("\ufeff"), newline=""))
    try:
        for record in reader:
            line = reader.line_num
            cells = [c.strip() for c in record]
            if not any(cells):
                continue
            if not rows and not errors and [c.lower() for c in cells[:2]] == ["name", "email"]:
                continue                                  # the header row
            if len(cells) != 2:
                errors.append(RowError(line, f"expected 2 columns (name,email), found {len(cells)}"))
                continue
            name, email = cells
            problem = None
            if not name:
                problem = "the name is empty"
            elif len(name) > 200:
                problem = "the name is longer than 200 characters"
            elif any(ord(ch) < 32 for ch in name):
                problem = "the name contains a control character"
            elif len(email) > 320 or not EMAIL.match(email):
                problem = f"{email!r} is not an e-mail address"
            elif email.lower() in seen:
                problem = f"{email} is already on line {seen[email.lower()]}"
            if problem:
                errors.append(RowError(line, problem))
                continue
            seen[email.lower()] = line
            rows.append((line, name, email))
            if len(rows) > MAX_ROWS:
                errors.append(RowError(line, f"a roster may have at most {MAX_ROWS} students"))
                break
    except csv.Error as e:
        errors.append(RowError(reader.line_num, f"not valid CSV ({e})"))
    if errors:
        raise RosterInvalid(errors)
    if not rows:
        raise RosterInvalid([RowError(1, "no students: send one 'name,email' row per student")])
    return rows


def import_roster(db: Session, text: str) -> list[Imported]:
    """Create the students of a roster in one transaction (see the module doc)."""
    rows = parse(text)
    keys = [email.lower() for _, _, email in rows]
    existing = {s.email_key: s for s in db.scalars(select(Student).where(Student.email_key.in_(keys)))}
    out: list[Imported] = []
    for _, name, email in rows:
        found = existing.get(email.lower())
        if found is not None:
            out.append(Imported(found, None, False))
            continue
        code = new_join_code()
        student = Student(name=name, email=email, email_key=email.lower(),
                          token_hash=hash_token(new_token()),    # never shown: claim by link
                          join_hash=hash_token(code))
        db.add(student)
        out.append(Imported(student, code, True))
    db.commit()
    return out


def reissue(db: Session, student: Student) -> str:
    """A new personal join code for ``student`` (the old link stops working)."""
    code = new_join_code()
    student.join_hash = hash_token(code)
    db.commit()
    return code
