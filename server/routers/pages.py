"""The two HTML pages: the home page (`GET /`) and a chapter page (`GET /chapters/{id}`).

The chapter's prose is rendered into the page here, on the server, so it reads without
JavaScript and arrives in the first response; the ES modules in ``static/js`` then mount the
simulation, quiz and lab widgets into the fragment's placeholders and fill in the student's
progress marks. Templates are plain ``string.Template`` files in ``server/templates/``.

The pages depend only on the lecture's content (read once), so each is rendered once and kept;
the handlers are ``async`` and answer from that copy, on the event loop, without a thread hop.
"""
from __future__ import annotations

import functools
from html import escape
from pathlib import Path
from string import Template

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from server import content

TEMPLATES_DIR = Path(__file__).resolve().parent.parent / "templates"
STATIC_JS = Path(__file__).resolve().parent.parent.parent / "static" / "js"

router = APIRouter(include_in_schema=False)

#: what a chapter's sims, lab and quiz are called on the chapter cards
FEATURE_LABELS = {"sims": "Live simulation", "lab": "Coding lab", "quiz": "Quiz"}


@functools.cache
def _template(name: str) -> Template:
    return Template((TEMPLATES_DIR / name).read_text(encoding="utf-8"))


def _page(*, title: str, body: str, script: str, body_class: str, description: str,
          body_data: str = "", head_extra: str = "") -> str:
    lec = content.lecture()
    return _template("layout.html").substitute(
        page_title=escape(title),
        description=escape(description),
        script=script,
        body_class=body_class,
        body_data=body_data,
        lecture_short=escape(_short_title(lec.title)),
        course=escape(lec.course),
        body=body,
        head_extra=head_extra,
    )


def _short_title(title: str) -> str:
    """The part of the lecture title before its colon, for the top bar."""
    return title.split(":", 1)[0].strip()


def _features(meta: content.ChapterMeta) -> str:
    items = []
    if meta.sims:
        items.append(f'<li class="feature feature-sim">{FEATURE_LABELS["sims"]}</li>')
    if meta.lab:
        items.append(f'<li class="feature feature-lab">{FEATURE_LABELS["lab"]}</li>')
    if meta.quiz:
        items.append(f'<li class="feature feature-quiz">{FEATURE_LABELS["quiz"]}</li>')
    return f'<ul class="features" aria-label="In this chapter">{"".join(items)}</ul>' if items else ""


def _data_attrs(meta: content.ChapterMeta) -> str:
    """Data attributes the page scripts read to compute progress marks."""
    return (f'data-chapter="{meta.id}" data-sims="{escape(" ".join(meta.sims))}" '
            f'data-lab="{escape(meta.lab or "")}" data-quiz="{escape(meta.quiz or "")}"')


def _chapter_item(meta: content.ChapterMeta) -> str:
    return (
        f'      <li class="chapter-item" {_data_attrs(meta)}>\n'
        f'        <a class="chapter-card" href="/chapters/{meta.id}">\n'
        f'          <span class="ch-num" aria-hidden="true">{meta.id}</span>\n'
        f'          <span class="ch-body">\n'
        f'            <span class="ch-title"><span class="visually-hidden">Chapter {meta.id}: </span>'
        f'{escape(meta.title)}</span>\n'
        f'            <span class="ch-summary">{escape(meta.summary)}</span>\n'
        f'          </span>\n'
        f'        </a>\n'
        f'        <div class="ch-foot">{_features(meta)}<span class="marks" data-marks></span></div>\n'
        f'      </li>'
    )


def _nav_item(meta: content.ChapterMeta, current: int) -> str:
    here = ' aria-current="page"' if meta.id == current else ""
    return (
        f'        <li {_data_attrs(meta)}><a href="/chapters/{meta.id}"{here}>'
        f'<span class="nav-num">{meta.id}</span>'
        f'<span class="nav-title">{escape(meta.title)}</span>'
        f'<span class="marks" data-marks></span></a></li>'
    )


@functools.cache
def _widget_modules() -> str:
    """Data attributes naming the widget modules that exist, so the page never asks for a
    missing one (a 404 there would be a console error and a broken widget)."""
    sims = sorted(p.stem for p in (STATIC_JS / "sims").glob("*.js")) if (STATIC_JS / "sims").is_dir() else []
    lab = "1" if (STATIC_JS / "lab.js").is_file() else "0"
    return f'data-sim-modules="{escape(" ".join(sims))}" data-lab-module="{lab}"'


def _pager(prev: content.ChapterMeta | None, nxt: content.ChapterMeta | None) -> str:
    parts = []
    if prev is not None:
        parts.append(
            f'      <a class="pager-link pager-prev" rel="prev" href="/chapters/{prev.id}">'
            f'<span class="pager-dir">← Previous · chapter {prev.id}</span>'
            f'<span class="pager-title">{escape(prev.title)}</span></a>')
    else:
        parts.append('      <a class="pager-link pager-prev" href="/">'
                     '<span class="pager-dir">← Back</span>'
                     '<span class="pager-title">All chapters</span></a>')
    if nxt is not None:
        parts.append(
            f'      <a class="pager-link pager-next" rel="next" href="/chapters/{nxt.id}">'
            f'<span class="pager-dir">Next · chapter {nxt.id} →</span>'
            f'<span class="pager-title">{escape(nxt.title)}</span></a>')
    else:
        parts.append('      <a class="pager-link pager-next" href="/">'
                     '<span class="pager-dir">Done →</span>'
                     '<span class="pager-title">Back to all chapters</span></a>')
    return "\n".join(parts)


@router.get("/", response_class=HTMLResponse)
async def home() -> HTMLResponse:
    return HTMLResponse(_home_html())


@functools.cache
def _home_html() -> str:
    lec = content.lecture()
    chapters = content.chapters()
    body = _template("home.html").substitute(
        course=escape(lec.course),
        title=escape(lec.title),
        subtitle=escape(lec.subtitle),
        prerequisites=escape(lec.prerequisites),
        chapter_items="\n".join(_chapter_item(c) for c in chapters),
    )
    return _page(title=lec.title, body=body, script="/static/js/home.js", body_class="page-home",
                 description=lec.subtitle)


@router.get("/chapters/{chapter_id}", response_class=HTMLResponse)
async def chapter_page(chapter_id: int) -> HTMLResponse:
    chapters = content.chapters()
    if not any(c.id == chapter_id for c in chapters):
        lec = content.lecture()
        body = _template("not_found.html").substitute(chapter_id=chapter_id,
                                                      last=len(chapters) - 1)
        return HTMLResponse(_page(title=f"No chapter {chapter_id} · {lec.title}", body=body,
                                  script="/static/js/home.js", body_class="page-missing",
                                  description=lec.subtitle), status_code=404)
    return HTMLResponse(_chapter_html(chapter_id))


@functools.cache
def _chapter_html(chapter_id: int) -> str:
    chapters = content.chapters()
    lec = content.lecture()
    meta = content.chapter(chapter_id)
    fragment = content.chapter_html(chapter_id)
    index = next(i for i, c in enumerate(chapters) if c.id == meta.id)
    prev = chapters[index - 1] if index > 0 else None
    nxt = chapters[index + 1] if index + 1 < len(chapters) else None
    body = _template("chapter.html").substitute(
        chapter_id=meta.id,
        position=f"{index + 1} of {len(chapters)}",
        title=escape(meta.title),
        summary=escape(meta.summary),
        nav_items="\n".join(_nav_item(c, meta.id) for c in chapters),
        html=fragment,
        pager=_pager(prev, nxt),
    )
    return _page(title=f"{meta.id}. {meta.title} · {_short_title(lec.title)}", body=body,
                 script="/static/js/chapter.js", body_class="page-chapter",
                 description=meta.summary, body_data=f"{_data_attrs(meta)} {_widget_modules()}")


@router.get("/instructor", response_class=HTMLResponse)
async def instructor_page() -> HTMLResponse:
    """The instructor's dashboard; its data comes from /api/instructor/* with the token."""
    return HTMLResponse(_instructor_html())


@functools.cache
def _instructor_html() -> str:
    lec = content.lecture()
    return _page(title=f"Instructor · {_short_title(lec.title)}", body=_template("instructor.html").template,
                 script="/static/js/instructor.js", body_class="page-instructor",
                 description="Class progress, quiz item analysis, submissions and gradebook.",
                 head_extra='<link rel="stylesheet" href="/static/css/instructor.css">\n'
                            '<meta name="referrer" content="same-origin">\n')
