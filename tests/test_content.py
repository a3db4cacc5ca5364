"""The lecture's content: chapter table, fragments, quizzes (SPEC §3)."""

from __future__ import annotations

import html
import os
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

from server import content  # noqa: E402

# SPEC §3: (id, sims, lab, quiz)
SPEC_TABLE = [
    (0, ["road"], None, "q0"),
    (1, [], None, "q1"),
    (2, ["bounds"], "dagger-aggregate", "q2"),
    (3, ["rock"], "mean-vs-mode", "q3"),
    (4, ["wind"], None, "q4"),
    (5, ["gail"], None, "q5"),
    (6, [], "gail-reward", "q6"),
    (7, ["denoise"], None, "q7"),
    (8, ["bench"], None, None),
    (9, [], None, None),
]
SIM_IDS = {"road", "bounds", "rock", "wind", "gail", "denoise", "bench"}
LAB_IDS = {"dagger-aggregate", "mean-vs-mode", "gail-reward"}

SEED_NAME = "lecture-6-imitation-learning-part-2.txt"
SEED_CANDIDATES = [
    Path(os.environ["LECTURE_SEED"]) if os.environ.get("LECTURE_SEED") else None,
    ROOT / "seed" / SEED_NAME,
    # the course's shared folder sits beside the checkout (or beside a folder holding it)
    *(folder / "shared" / "seed" / SEED_NAME for folder in ROOT.parents),
]
RUN = 12  # no run of this many consecutive words may be shared with the seed


class _Fragment(HTMLParser):
    """Collects visible text, widget placeholders, tags used and script presence."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.text: list[str] = []
        self.widgets: list[tuple[str, str]] = []
        self.tags: list[str] = []
        self.handlers: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        a = dict(attrs)
        self.handlers += [k for k in a if k.startswith("on")]
        classes = (a.get("class") or "").split()
        for kind, attr in (("sim-widget", "data-sim"), ("lab-widget", "data-lab"),
                           ("quiz-widget", "data-quiz")):
            if kind in classes:
                self.widgets.append((kind, a.get(attr, "")))

    def handle_data(self, data):
        self.text.append(data)


def parse(fragment: str) -> _Fragment:
    p = _Fragment()
    p.feed(fragment)
    p.close()
    return p


def words(text: str) -> list[str]:
    text = html.unescape(text).lower().replace("’", "'")
    return re.findall(r"[^\W_]+(?:'[^\W_]+)?", text)


def prose_words(fragment: str) -> list[str]:
    return words(" ".join(parse(fragment).text))


def all_chapter_ids():
    return [c.id for c in content.chapters()]


# --- the chapter table -------------------------------------------------------------------

def test_ten_chapters_in_spec_order_with_their_widgets():
    got = [(c.id, c.sims, c.lab, c.quiz) for c in content.chapters()]
    assert got == SPEC_TABLE


def test_chapter_metadata_is_complete():
    slugs = set()
    for c in content.chapters():
        assert c.title.strip() and c.summary.strip()
        assert c.summary.rstrip().endswith("."), c.id
        assert c.summary.count(". ") == 0, f"chapter {c.id}: summary should be one sentence"
        slugs.add(c.slug)
    assert len(slugs) == 10


def test_unknown_chapter_and_quiz_raise_keyerror():
    with pytest.raises(KeyError):
        content.chapter(10)
    with pytest.raises(KeyError):
        content.chapter_html(-1)
    with pytest.raises(KeyError):
        content.quiz("q8")


def test_lecture_metadata():
    lec = content.lecture()
    assert "Imitation Learning" in lec.title
    assert lec.subtitle and lec.course and lec.prerequisites


# --- the fragments ------------------------------------------------------------------------

@pytest.mark.parametrize("cid", range(10))
def test_fragment_has_exactly_the_placeholders_its_metadata_names(cid):
    meta = content.chapter(cid)
    frag = parse(content.chapter_html(cid))
    expected = sorted(
        [("sim-widget", s) for s in meta.sims]
        + ([("lab-widget", meta.lab)] if meta.lab else [])
        + ([("quiz-widget", meta.quiz)] if meta.quiz else [])
    )
    assert sorted(frag.widgets) == expected


@pytest.mark.parametrize("cid", range(10))
def test_fragment_is_a_fragment_without_script(cid):
    src = content.chapter_html(cid)
    frag = parse(src)
    assert src.lstrip().startswith(("<section", "<p")), "start at the first <section> or <p>"
    for banned in ("html", "head", "body", "script", "style", "iframe", "img", "h1"):
        assert banned not in frag.tags, f"chapter {cid} uses <{banned}>"
    assert not frag.handlers, f"chapter {cid} has inline event handlers {frag.handlers}"
    assert "javascript:" not in src.lower()


@pytest.mark.parametrize("cid", range(10))
def test_every_widget_has_a_lead_in_paragraph(cid):
    src = content.chapter_html(cid)
    for m in re.finditer(r'<div class="(sim|lab)-widget"', src):
        before = src[: m.start()].rstrip()
        assert before.endswith("</p>"), f"chapter {cid}: widget at {m.start()} needs a lead-in"
        lead = before[before.rfind("<p") :]
        assert len(prose_words(lead)) >= 25, f"chapter {cid}: lead-in too short"


@pytest.mark.parametrize("cid", range(8))
def test_core_chapters_have_substantial_prose(cid):
    assert len(prose_words(content.chapter_html(cid))) >= 400


@pytest.mark.parametrize("cid", [8, 9])
def test_closing_chapters_are_complete(cid):
    assert len(prose_words(content.chapter_html(cid))) >= 250


def test_tables_are_html_and_scroll_on_phones():
    for cid in all_chapter_ids():
        src = content.chapter_html(cid)
        n_tables = src.count("<table")
        assert n_tables == src.count('<div class="table-wrap">'), cid
    assert "<table" in content.chapter_html(4)  # CARLA / RMA / drone
    assert "<table" in content.chapter_html(7)  # GMM / CVAE / GAN / diffusion
    assert "<table" in content.chapter_html(9)  # when to reach for which


def test_diagrams_are_html():
    assert 'class="loop' in content.chapter_html(1)  # DAgger loop
    assert 'class="stages' in content.chapter_html(4)  # teacher, then student
    assert 'class="loop' in content.chapter_html(6)  # GAIL loop
    assert 'class="dchain' in content.chapter_html(7)  # forward / reverse diffusion


@pytest.mark.parametrize("needle,cid", [
    ("ε·H", 0), ("Ross", 0), ("Ross, Gordon", 1), ("𝒟 ∪", 1), ("no-regret", 2),
    ("CARLA", 4), ("RMA", 4), ("Ho and Ermon", 5), ("TRPO", 6), ("−log(1 − D", 6),
    ("Chi et al.", 7), ("46.9", 7), ("ACT", 7), ("Zhao", 7), ("0.08", 8),
    # science the lecture must get right (issue: ch1, ch3, ch4, ch2)
    ("Three of them are new compared with BC", 1), ("best", 2), ("mixture", 2),
    ("centre of mass", 4), ("motor strength", 4), ("Lee", 4),
    ("de Haan", 3), ("Wen et al.", 3), ("causal confusion", 3), ("copycat", 3),
    ("occupancy measure", 5), ("Jensen–Shannon", 5), ("causal entropy", 5),
    ("Kostrikov", 6), ("DDIM", 7), ("deterministic", 7), ("bc_chunks", None),
])
def test_lecture_facts_are_taught(needle, cid):
    if cid is None:  # a hook name, not prose: checked in the chapters' control hooks
        assert any(f"={needle}" in content.chapter_html(c) for c in all_chapter_ids())
        return
    assert needle in html.unescape(content.chapter_html(cid))


def test_only_step_one_is_not_called_the_only_new_step():
    src = html.unescape(content.chapter_html(1))
    assert "Only step 1 is new" not in src


def test_rma_row_lists_rma_inputs_not_lee_et_al():
    src = html.unescape(content.chapter_html(4))
    rma_row = next(r for r in re.findall(r"<tr>.*?</tr>", src, flags=re.S) if "RMA" in r)
    assert "contact forces" not in rma_row and "pushes" not in rma_row
    for factor in ("mass", "centre of mass", "motor strength", "friction", "terrain"):
        assert factor in rma_row


# --- formulas ---------------------------------------------------------------------------

def _maths(cid: int) -> list[str]:
    return re.findall(r"<math\b.*?</math>", content.chapter_html(cid), flags=re.S)


@pytest.mark.parametrize("cid,needles", [
    (5, ["<msub><mi>ρ</mi><mi>π</mi></msub>", "<munder><mi>min</mi><mi>π</mi></munder>",
         "<munder><mi>max</mi><mi>D</mi></munder>", "<mi>𝓗</mi>"]),       # GAIL's game
    (7, ["<msqrt><msub><mover><mi>α</mi>", "<msub><mi>ξ</mi><mi>θ</mi></msub>",  # forward, loss
         "<msup><mi>A</mi><mrow><mi>k</mi><mo>−</mo><mn>1</mn></mrow></msup>"]),  # a DDPM step
])
def test_formulas_are_typeset_as_mathml(cid, needles):
    maths = " ".join(_maths(cid))
    for needle in needles:
        assert needle in maths, needle


def test_mathml_is_well_formed_and_uses_core_elements():
    core = {"math", "mrow", "mi", "mn", "mo", "msub", "msup", "msubsup", "mfrac", "msqrt",
            "mover", "munder", "munderover", "mspace", "mtext"}
    for cid in all_chapter_ids():
        for m in _maths(cid):
            tags = re.findall(r"<(/?)([a-z]+)\b[^>]*?(/?)>", m)
            stack = []
            for closing, tag, selfclosing in tags:
                assert tag in core, f"chapter {cid}: <{tag}> is not MathML Core"
                if selfclosing:
                    continue
                if closing:
                    assert stack and stack.pop() == tag, f"chapter {cid}: unbalanced <{tag}>"
                else:
                    stack.append(tag)
            assert not stack, f"chapter {cid}: unclosed {stack}"
            assert "mathvariant" not in m  # not in MathML Core: use the Unicode letter


# --- notation: one symbol per idea --------------------------------------------------------

def test_the_dataset_is_calligraphic_and_the_discriminator_plain():
    for cid in all_chapter_ids():
        text = html.unescape(" ".join(parse(content.chapter_html(cid)).text))
        assert not re.search(r"\bD ←|\bD ∪|all of D\b", text), f"chapter {cid}: dataset written D"
        if cid in (5, 6):
            assert "𝒟" not in text.replace("the dataset as 𝒟", ""), cid


def test_diffusion_noise_is_not_the_error_rate():
    text = html.unescape(content.chapter_html(7))
    assert "ε<sub>θ</sub>" not in text and "εθ" not in text
    assert "ξ" in text


def test_teacher_and_student_only_where_a_privileged_teacher_is_meant():
    for cid in (5, 6):
        text = html.unescape(" ".join(parse(content.chapter_html(cid)).text)).lower()
        text = re.sub(r"privileged[- ]teacher", "", text)  # a pointer back to chapter 4
        assert "teacher" not in text and "student" not in text, cid


def test_chapter_nine_has_a_notation_box():
    src = content.chapter_html(9)
    assert 'class="callout callout-note notation"' in src
    box = src[src.index('class="callout callout-note notation"'):]
    box = box[: box.index("</aside>")]
    for symbol in ("ε", "𝒟", "D", "ρ", "ξ", "π*", "H"):
        assert symbol in html.unescape(box), symbol


def test_css_styles_the_classes_the_fragments_use():
    css = (ROOT / "static" / "css" / "content.css").read_text(encoding="utf-8")
    used: set[str] = set()
    for cid in all_chapter_ids():
        for cls in re.findall(r'class="([^"]+)"', content.chapter_html(cid)):
            used.update(cls.split())
    front_end = {"sim-widget", "lab-widget", "quiz-widget"}  # mounted by the page's JS
    missing = sorted(c for c in used - front_end if f".{c}" not in css)
    assert not missing, f"classes without styles: {missing}"
    assert "@media" in css and "overflow-x" in css


# --- quizzes ------------------------------------------------------------------------------

def test_eight_quizzes_one_per_core_chapter():
    qs = content.quizzes()
    assert [q.id for q in qs] == [f"q{i}" for i in range(8)]
    assert [q.chapter for q in qs] == list(range(8))
    for q in qs:
        assert content.chapter(q.chapter).quiz == q.id


def test_quiz_shape():
    for q in content.quizzes():
        assert 3 <= len(q.choices) <= 5
        assert 0 <= q.answer < len(q.choices)
        assert len(q.explanations) == len(q.choices)
        assert len(set(q.choices)) == len(q.choices)
        assert all(len(words(e)) >= 12 for e in q.explanations), q.id


def _key_and_others(q):
    lengths = [len(c) for c in q.choices]
    key = lengths[q.answer]
    others = [n for i, n in enumerate(lengths) if i != q.answer]
    return key, others


def test_length_gives_the_answer_away_in_no_quiz():
    """A student who always picks the longest (or shortest) choice must not do well."""
    qs = content.quizzes()
    longest = [q.id for q in qs if _key_and_others(q)[0] >= max(_key_and_others(q)[1])]
    shortest = [q.id for q in qs if _key_and_others(q)[0] <= min(_key_and_others(q)[1])]
    assert len(longest) <= 2, f"the key is the longest choice in {longest}"
    assert len(shortest) <= 2, f"the key is the shortest choice in {shortest}"
    for q in qs:
        key, others = _key_and_others(q)
        mean = sum(others) / len(others)
        assert 0.75 * mean <= key <= 1.3 * mean, f"{q.id}: key {key} chars vs others' mean {mean:.0f}"


def test_explanations_do_not_repeat_the_verdict():
    """The quiz widget prints "Correct." / "Not quite." itself; an explanation that starts
    with a verdict would print it twice."""
    for q in content.quizzes():
        for e in q.explanations:
            assert not re.match(r"(correct|right|wrong|incorrect|not quite)\b", e.strip(), re.I), q.id


def test_correct_answer_position_varies():
    positions = [q.answer for q in content.quizzes()]
    assert len(set(positions)) >= 3
    assert max(positions.count(p) for p in set(positions)) <= 3


def test_public_quiz_leaks_no_key():
    for q in content.quizzes():
        pub = q.public()
        assert set(pub) == {"id", "chapter", "question", "choices"}
        flat = repr(pub)
        for e in q.explanations:
            assert e not in flat


def test_quiz_model_rejects_inconsistent_keys():
    base = dict(id="x", chapter=0, question="?", choices=["a", "b", "c"],
                explanations=["1", "2", "3"])
    with pytest.raises(ValueError):
        content.Quiz(**{**base, "answer": 3})
    with pytest.raises(ValueError):
        content.Quiz(**{**base, "answer": 0, "explanations": ["1", "2"]})


# --- fresh words --------------------------------------------------------------------------

def _seed_text() -> str:
    for p in SEED_CANDIDATES:
        if p is not None and p.is_file():
            return p.read_text(encoding="utf-8")
    if os.environ.get("CI"):
        pytest.fail("the seed lecture is needed for the fresh-words check (set LECTURE_SEED)")
    pytest.skip("seed lecture not available (set LECTURE_SEED)")


def _runs(ws: list[str]) -> set[tuple[str, ...]]:
    return {tuple(ws[i : i + RUN]) for i in range(len(ws) - RUN + 1)}


def _our_texts():
    for c in content.chapters():
        yield f"chapter {c.id}", prose_words(content.chapter_html(c.id))
        yield f"chapter {c.id} summary", words(c.title + " " + c.summary)
    for q in content.quizzes():
        yield q.id, words(" ".join([q.question, *q.choices, *q.explanations]))
    lec = content.lecture()
    yield "lecture", words(" ".join([lec.title, lec.subtitle, lec.prerequisites]))


def test_no_twelve_word_run_is_shared_with_the_seed():
    seed = _runs(words(_seed_text()))
    for name, ws in _our_texts():
        shared = _runs(ws) & seed
        assert not shared, f"{name} repeats the seed: {' '.join(sorted(shared)[0])!r}"


# --- the controls the prose names exist in the widgets ------------------------------------

#: buttons every sim widget has (static/js/simwidget.js), whatever the sim
FRAMEWORK_CONTROLS = {"run": "Run", "step": "Step", "reset": "Reset"}
#: hooks the prose may already use for controls a sim is about to gain (SPEC v2 §6 adds
#: `bc_chunks` to the bench); drop an entry once the manifest publishes it
PENDING_CONTROLS: set[tuple[str, str]] = set()


class _Controls(HTMLParser):
    """Collects (data-ctl, text) for every element marked as a named control."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.found: list[tuple[str, str]] = []
        self._open: list[list] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for item in self._open:
            item[2] += 1
        if "data-ctl" in a:
            assert "ctl" in (a.get("class") or "").split(), f"data-ctl={a['data-ctl']} without class ctl"
            self._open.append([a["data-ctl"], "", 0])

    def handle_endtag(self, tag):
        for item in list(self._open):
            if item[2] == 0:
                self.found.append((item[0], item[1].strip()))
                self._open.remove(item)
            else:
                item[2] -= 1

    def handle_data(self, data):
        for item in self._open:
            item[1] += data


def named_controls(fragment: str) -> list[tuple[str, str]]:
    p = _Controls()
    p.feed(fragment)
    p.close()
    return p.found


def _norm(text: str) -> str:
    """Compare labels by their letters and digits only: "BC (chunks)" ~ "BC chunks"."""
    return "".join(ch for ch in text.casefold() if ch.isalnum())


def _manifest_labels(sim: dict) -> dict[str, str | None]:
    """Every control a sim publishes, by hook name → the label the widget shows (None if the
    manifest does not say). Hook names: a param (`epsilon`), a choice (`method=dagger`), a
    command (`evaluate`, `measure`). Reads both manifest shapes: `commands` as a list of names
    or as {name: {label, ...}}."""
    out: dict[str, str | None] = {}
    labels = sim.get("labels") or {}
    for name, p in sim["params"].items():
        out[name] = p.get("label")
        for choice in p.get("choices") or []:
            out[f"{name}={choice}"] = labels.get(choice)
    commands = sim["commands"]
    if isinstance(commands, dict):
        for name, spec in commands.items():
            out[name] = (spec or {}).get("label")
    else:
        for name in commands:
            out[name] = None
    return out


def test_every_named_control_exists_in_its_widget(client):
    manifest = {s["id"]: s for s in client.get("/api/sims").json()}
    problems = []
    for c in content.chapters():
        found = named_controls(content.chapter_html(c.id))
        if not c.sims:
            assert not found, f"chapter {c.id} has no widget but names controls {found}"
            continue
        assert len(c.sims) == 1, "a chapter with two sims needs data-sim on its hooks"
        sim_id = c.sims[0]
        published = _manifest_labels(manifest[sim_id])
        for hook, text in found:
            if hook in FRAMEWORK_CONTROLS:
                if _norm(text) != _norm(FRAMEWORK_CONTROLS[hook]):
                    problems.append(f"ch{c.id}: {text!r} for the {FRAMEWORK_CONTROLS[hook]} button")
                continue
            if hook not in published:
                if (sim_id, hook) not in PENDING_CONTROLS:
                    problems.append(f"ch{c.id}: {sim_id} has no control {hook!r} (named {text!r})")
                continue
            label = published[hook]
            if label is not None and _norm(label) != _norm(text):
                problems.append(f"ch{c.id}: {hook!r} is labelled {label!r}, the prose says {text!r}")
    assert not problems, "\n".join(problems)


def test_chapters_with_a_widget_name_its_controls():
    for c in content.chapters():
        if c.sims:
            hooks = {h for h, _ in named_controls(content.chapter_html(c.id))}
            assert "evaluate" in hooks, f"chapter {c.id} never names its evaluate button"


def test_control_parser_reads_nested_markup():
    got = named_controls('<p>Press <span class="ctl" data-ctl="evaluate">Run <b>200</b> episodes</span>.</p>')
    assert got == [("evaluate", "Run 200 episodes")]
