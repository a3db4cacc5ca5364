"""Every benchmark in one run (``make bench``): each SPEC §10 figure beside its target and its
same-run baseline, in under 15 minutes on the 2-core reference machine.

    .venv/bin/python tests/bench/run_all.py [--quick] [--soak MINUTES] [--only sims,class,...]

Each benchmark runs in a fresh interpreter (a subprocess) and starts its own server, so no
run warms another's caches. Baselines are measured in the same run by the benchmark itself:
a bare WebSocket server sending the same bytes at the same rate (sims), a fresh Python
interpreter per submission (grading), the idle server (class). Parts: ``sims`` (every sim's
sessions), ``class-at-once`` (200 students connecting together), ``grading`` (paced and
saturated), ``class`` (300 students in a minute), ``training`` (``lecture train``, cold),
``page`` (the browser's page-weight test), ``hostile`` (the grader's hostile suite and the
honest-grade-under-attack benchmark), ``durability`` (the kill -9 test), ``fuzz`` (the socket
fuzzing with more cases), ``soak`` (with ``--soak``). ``--quick`` shortens every run (for a
look, not for figures). Each row is printed once, in the table at the end (also when a part
fails or the run is interrupted); while it runs, each part's own output is shown.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
BENCH = ROOT / "tests" / "bench"
sys.path.insert(0, str(BENCH))
from bench_sessions import gap_target_ms  # noqa: E402  (the one definition of the gap bound)
#: (sim, sessions, fps): every sim at 200 × 30 fps, gail at 20 sessions at its own rate
SIM_RUNS = [("road", 200, 30), ("bounds", 200, 30), ("rock", 200, 30), ("wind", 200, 30),
            ("denoise", 200, 30), ("bench", 200, 30), ("gail", 20, 5)]
PARTS = ("sims", "class-at-once", "grading", "class", "training", "page", "hostile",
         "durability", "fuzz", "soak")

rows: list[tuple[str, str, str, str, str]] = []   # what, figure, target, baseline, verdict


def row(what: str, figure: str, target: str, baseline: str, ok: bool | None) -> None:
    """A SPEC §10 row for the table at the end (the only place rows are printed)."""
    verdict = "—" if ok is None else ("met" if ok else "NOT met")
    rows.append((what, figure, target, baseline, verdict))


def not_json(line: str) -> bool:
    return not line.startswith(("JSON ", "{"))


def run(cmd: list[str], timeout: float, env: dict | None = None,
        show=not_json) -> tuple[str, float]:
    t0 = time.monotonic()
    print(f"\n$ {' '.join(str(c) for c in cmd)}", flush=True)
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                           env={**os.environ, **(env or {})})
        out = p.stdout + p.stderr
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        out += f"\n(timed out after {timeout:.0f} s)"
    shown: list[str] = []
    for line in out.strip().splitlines():
        # a progress bar's last state is written twice (its final refresh, then its close)
        if show(line) and (not shown or line.strip() != shown[-1].strip()):
            shown.append(line)
    tail = "\n".join(shown[-12:])
    print(tail, flush=True)
    return out, time.monotonic() - t0


def json_line(out: str, prefix: str = "JSON ") -> dict | None:
    """The last line of ``out`` that is ``prefix`` and a JSON object (lines after it, e.g. a
    child process's complaint on stderr, are passed over)."""
    for line in reversed(out.splitlines()):
        if line.startswith(prefix + "{"):
            return json.loads(line[len(prefix):])
    return None


def sims_part(seconds: float) -> None:
    for sim, n, fps in SIM_RUNS:
        out, _ = run([PY, BENCH / "bench_sessions.py", "--sim", sim, "--sessions", str(n),
                      "--fps", str(fps), "--seconds", str(seconds), "--json"], 300)
        r = json_line(out)
        if r is None:
            row(f"sims: {sim}", "failed to run", "", "", False)
            continue
        s, b = r["result"], r["bare"]
        row(f"sims: {sim} {n}×{fps:g} fps", f"gap p99 {s['gap_p99_ms']:.0f} ms, first frame p50 "
            f"{s['first_frame_p50_ms']:.0f} ms, dropped {s['dropped']}, "
            f"{s['mean_frame_bytes']:.0f} B/frame",
            f"p99 ≤ {gap_target_ms(fps):.0f} ms, first ≤ 50 ms, none dropped",
            f"bare p99 {b['gap_p99_ms']:.0f} ms, first {b['first_frame_p50_ms']:.0f} ms", r["met"])


def class_at_once_part(seconds: float) -> None:
    out, _ = run([PY, BENCH / "bench_sessions.py", "--sim", "road", "--sessions", "200",
                  "--seconds", str(seconds), "--class-at-once", "--json"], 300)
    r = json_line(out)
    if r is None:
        row("class at once (road)", "failed to run", "", "", False)
        return
    s, b = r["result"], r["bare"]
    row("class at once: 200 tokens within 1 s (road)",
        f"ready p50 {s['ready_p50_ms']:.0f} / p99 {s['ready_p99_ms']:.0f} ms, first frame p50 "
        f"{s['first_frame_p50_ms']:.0f} / p99 {s['first_frame_p99_ms']:.0f} ms, gap p99 "
        f"{s['gap_p99_ms']:.0f} ms, dropped {s['dropped']}",
        "ready ≤ 500 ms, first ≤ 50 ms, p99 ≤ 100 ms",
        f"bare: connect p99 {b['ready_p99_ms']:.0f} ms, gap p99 {b['gap_p99_ms']:.0f} ms", r["met"])


def grading_part(quick: bool) -> None:
    # 16 × 20 submissions give the p99; 16 × 4 fresh interpreters the baseline (under 15 min)
    per = ["--per-client", "10", "--baseline-per-client", "3"] if quick else \
        ["--per-client", "20", "--baseline-per-client", "4"]
    for label, extra in (("paced, 16 clients × 2/s", ["--rate", "2"]), ("saturated, 16 clients", [])):
        out, _ = run([PY, BENCH / "bench_grading.py", "--json", *per, *extra], 400)
        r = json_line(out, prefix="")
        if not r or "sandbox" not in r:
            row(f"grading {label}", "failed to run", "", "", False)
            continue
        s, f = r["sandbox"], r.get("fresh", {})
        if extra:
            row(f"grading {label}", f"p50 {s['p50_ms']:.0f} ms, p99 {s['p99_ms']:.0f} ms",
                "p50 ≤ 30 ms, p99 ≤ 150 ms, ≥ 3× fresh",
                f"fresh python p50 {f.get('p50_ms', float('nan')):.0f} ms "
                f"({r.get('ratio_p50', float('nan')):.1f}×)",
                s["p50_ms"] <= 30 and s["p99_ms"] <= 150 and r.get("ratio_p50", 0) >= 3)
        else:
            row(f"grading {label}", f"{s['per_s']:.0f} graded/s", "≥ 150/s, ≥ 3× fresh",
                f"fresh python {f.get('per_s', float('nan')):.0f}/s "
                f"({r.get('ratio_throughput', float('nan')):.1f}×)",
                s["per_s"] >= 150 and r.get("ratio_throughput", 0) >= 3)


def class_part(quick: bool, dev_grader: bool) -> None:
    # students still unfinished a minute after the window are cut off (and count as errors)
    args = ["--students", "60", "--window", "15", "--grace", "60"] if quick else ["--grace", "60"]
    out, _ = run([PY, BENCH / "bench_class.py", "--json", *args,
                  *(["--dev-grader"] if dev_grader else [])], 600,
                 )
    r = json_line(out)
    n = 60 if quick else 300
    if r is None:
        row(f"class: {n} students in a minute", "failed to run", "", "", False)
        return
    row(f"class: {r['students']} students within {r['window_s']:g} s",
        f"worst p99 {r['worst_p99_ms']:.0f} ms ({r['worst_endpoint']}), {r['errors']} errors; "
        f"grading p50 {r['grading_p50_ms']:.0f} / p99 {r['grading_p99_ms']:.0f} ms; "
        f"{r['server_cpu_ms_per_request']:.1f} ms server CPU a request",
        "p99 ≤ 200 ms every endpoint but grading, no error",
        f"idle server: worst p99 {r['idle_worst_p99_ms']:.0f} ms", r["met"])


def training_part() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        # the progress bars redraw with carriage returns: show each sim's last line only
        out, took = run([str(ROOT / ".venv" / "bin" / "lecture"), "train", "--data-dir", tmp],
                        600, env={"OMP_NUM_THREADS": "1"}, show=lambda line: "done in" in line)
    ok = "timed out" not in out
    row("training: lecture train, cold", f"{took:.0f} s" if ok else "timed out", "≤ 90 s",
        "—", ok and took <= 90)


def pytest_part(what: str, files: list[str], target: str, timeout: float,
                env: dict | None = None) -> None:
    """A row whose figure is a test suite's outcome (the suite asserts the target)."""
    out, took = run([PY, "-m", "pytest", "-q", "-p", "no:cacheprovider", *files], timeout,
                    env=env)
    last = out.strip().splitlines()[-1] if out.strip() else "no output"
    ok = " passed" in last and "failed" not in last and "error" not in last
    row(what, f"{last.strip('= ')} ({took:.0f} s)", target, "—", ok)


def page_part() -> None:
    pytest_part("page: each chapter page, cold browser cache",
                ["tests/browser/test_chapter_page.py", "-k", "transfers_at_most_300_kb"],
                "≤ 300 KB transferred (Viser excluded)", 600, env={"CI": "true"})


def hostile_part(quick: bool) -> None:
    pytest_part("hostile code: the grader's hostile suite",
                sorted(str(p.relative_to(ROOT)) for p in (ROOT / "tests" / "grader")
                       .glob("test_hostile_*.py")), "every case contained", 900)
    out, _ = run([PY, BENCH / "bench_grader_attack.py", "--seconds", "8" if quick else "20"], 300)
    ratios = [line.strip().split(" · ")[0] for line in out.splitlines() if "× quiet" in line]
    row("hostile code: /healthz during each attack", "; ".join(ratios) or "failed to run",
        "server healthy (p95 ≤ 2× quiet)", "the quiet server, same run",
        bool(ratios) and all("OK" in r for r in ratios))


def durability_part() -> None:
    pytest_part("durability: kill -9 mid-class", ["tests/class/test_durability.py"],
                "no acknowledged submission lost", 600)


def fuzz_part(examples: int) -> None:
    out, took = run([PY, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                     "tests/test_fuzz_sockets.py"], 900,
                    env={"LECTURE_FUZZ_EXAMPLES": str(examples)})
    last = out.strip().splitlines()[-1] if out.strip() else "no output"
    row(f"fuzz: {examples} streams per sim", last, "all pass", "—", " passed" in last
        and "failed" not in last)


def soak_part(minutes: float) -> None:
    out, _ = run([PY, BENCH / "bench_soak.py", "--minutes", str(minutes), "--json"],
                 minutes * 60 + 300)
    r = json_line(out)
    if r is None:
        row("soak", "failed to run", "", "", False)
        return
    row(f"soak: 200 sessions + submissions, {minutes:g} min",
        f"RSS {r['rss_start_kb'] / 1024:.0f} → {r['rss_end_kb'] / 1024:.0f} MB "
        f"({r['rss_growth_pct']:+.1f} %), dropped {r['dropped']}, gap p99 {r['gap_p99_ms']:.0f} ms, "
        f"grading p50 {r['grading_p50_ms']:.0f} / p99 {r['grading_p99_ms']:.0f} ms "
        f"({r['grading_errors']} errors)",
        "RSS < +10 %, none dropped", "—", r["met"])


def table(t0: float) -> None:
    print(f"\nSPEC §10 — {time.monotonic() - t0:.0f} s in all, load average "
          f"{os.getloadavg()[0]:.1f} at the end ({os.cpu_count()} CPUs, shared)")
    w = [max(len(r[i]) for r in rows) for i in range(5)] if rows else [0] * 5
    for r in [("what", "figure", "target", "same-run baseline", "")] + rows:
        print("  " + " | ".join(c.ljust(w[i]) for i, c in enumerate(r)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--soak", type=float, default=0.0, help="minutes of soak (0: none)")
    ap.add_argument("--only", default=",".join(p for p in PARTS if p != "soak"),
                    help=f"comma-separated parts of {', '.join(PARTS)}")
    ap.add_argument("--dev-grader", action="store_true",
                    help="the class server grades without the full sandbox (a layer missing)")
    args = ap.parse_args()
    parts = set(args.only.split(",")) | ({"soak"} if args.soak else set())
    unknown = parts - set(PARTS)
    if unknown:
        ap.error(f"unknown part(s) {', '.join(sorted(unknown))}; known: {', '.join(PARTS)}")
    t0 = time.monotonic()
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start")
    steps = [("sims", lambda: sims_part(4 if args.quick else 10)),
             ("class-at-once", lambda: class_at_once_part(4 if args.quick else 10)),
             ("grading", lambda: grading_part(args.quick)),
             ("class", lambda: class_part(args.quick, args.dev_grader)),
             ("training", training_part),
             ("page", page_part),
             ("hostile", lambda: hostile_part(args.quick)),
             ("durability", durability_part),
             ("fuzz", lambda: fuzz_part(8 if args.quick else 12)),
             ("soak", lambda: soak_part(args.soak))]
    try:
        for name, step in steps:
            if name in parts:
                started = time.monotonic()
                step()
                print(f"[{name}: {time.monotonic() - started:.0f} s, load average "
                      f"{os.getloadavg()[0]:.1f}]", flush=True)
    finally:
        table(t0)


if __name__ == "__main__":
    main()
