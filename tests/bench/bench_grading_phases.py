"""Benchmark (not a test): where the time of one graded submission goes, phase by phase.

    .venv/bin/python tests/bench/bench_grading_phases.py [--runs 60] [--lab mean-vs-mode]

One submission at a time (no contention of its own), the real sandboxed grader with no warm
children (so fork and confinement are on the path and measurable), the lab's real hidden
tests, the real SQLite storage. Per phase: median wall milliseconds, and where known the CPU
it burns and in which process. The phases:

  zygote fork      parent asks, the zygote forks, pidfd + pipe ends come back (parent wall)
  confine + hello  the child applies every layer and says hello (child-reported per layer)
  vet (/proc)      the parent re-checks the child's layers from outside
  load code        send the code, the child compiles and runs it, replies
  hidden tests     the lab's tests: calls, replies decoded, the parent's numpy work
  close + reap     SIGKILL, fds closed; the zygote reaps (child exit CPU from rusage)
  result JSON      LabResult → JSON (what is stored and what the HTTP reply carries)
  SQLite commit    one Submission row, synchronous=FULL (as served) and NORMAL (WAL)
  HTTP             POST → 201 through uvicorn minus the grading (in-process runner)

The machine is shared: figures are medians over --runs, and relative sizes matter most.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
REF_CODE = [""]
sys.path.insert(0, str(ROOT))


def med(xs) -> float:
    return 1e3 * statistics.median(xs) if xs else float("nan")


def proc_cpu(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def profile_sandbox(lab, runs: int) -> dict:
    from server.grader import Grader
    from server.labs import driver

    grader = Grader(warm_children=0)
    grader.start()
    if not grader.status()["available"]:
        sys.exit(f"grader unavailable: {grader.status()['reason']}")
    phases = {k: [] for k in ("fork", "hello", "vet", "load", "tests", "close", "total")}
    layer_ms: dict[str, list[float]] = {}
    child_cpu, parent_cpu = [], []
    zpid = grader.zygote_info["pid"]
    orig_fork, orig_vet = grader._zygote_fork, grader._vet_child
    marks: dict[str, float] = {}

    def timed_fork():
        t = time.perf_counter()
        f = orig_fork()
        marks["forked"] = time.perf_counter()
        marks["fork"] = marks["forked"] - t
        return f

    def timed_vet(pid, layers, errors):
        marks["hello"] = time.perf_counter() - marks["forked"]
        t = time.perf_counter()
        orig_vet(pid, layers, errors)
        marks["vet"] = time.perf_counter() - t

    orig_ready = grader._ready_child

    def timed_ready(deadline, vet=True):
        forked, hello = orig_ready(deadline, vet=vet)
        marks["timings_ms"] = dict(hello.get("timings_ms") or {})
        return forked, hello

    grader._zygote_fork, grader._vet_child, grader._ready_child = timed_fork, timed_vet, timed_ready
    code = REF_CODE[0]

    class Runner:
        limits = grader.limits

        def __init__(self):
            self.session_obj = None

        def session(self, code):
            outer = self

            class Timed:
                def __enter__(self_inner):
                    t = time.perf_counter()
                    outer.s = grader.session(code)
                    child = outer.s.__enter__()
                    marks["enter"] = time.perf_counter() - t
                    marks["tests0"] = time.perf_counter()
                    return child

                def __exit__(self_inner, *exc):
                    marks["tests"] = time.perf_counter() - marks["tests0"]
                    t = time.perf_counter()
                    forked = outer.s._forked
                    outer.s.__exit__(*exc)
                    marks["close"] = time.perf_counter() - t
                    if forked is not None:
                        forked.exit.event.wait(2)
                        marks["child_cpu"] = forked.exit.cpu or 0.0
            return Timed()

    runner = Runner()
    for i in range(runs + 5):
        z0, p0, t0 = proc_cpu(zpid), time.process_time(), time.perf_counter()
        result = driver.grade(lab, code, runner, seed=i)
        total = time.perf_counter() - t0
        assert result.score == result.max_score, result
        if i < 5:
            continue
        phases["fork"].append(marks["fork"])
        phases["hello"].append(marks["hello"])
        phases["vet"].append(marks["vet"])
        phases["load"].append(marks["enter"] - marks["fork"] - marks["hello"] - marks["vet"])
        phases["tests"].append(marks["tests"])
        phases["close"].append(marks["close"])
        phases["total"].append(total)
        child_cpu.append(marks.get("child_cpu", 0.0))
        parent_cpu.append(time.process_time() - p0)
        phases.setdefault("zygote_cpu", []).append(proc_cpu(zpid) - z0)
        for name, ms in marks.get("timings_ms", {}).items():
            layer_ms.setdefault(name, []).append(ms / 1e3)
    grader.stop()
    return {"phases": phases, "child_cpu": child_cpu, "parent_cpu": parent_cpu, "layers": layer_ms}


def profile_storage(lab, runs: int) -> dict:
    from server.db import Database, Submission
    from server.labs import driver
    from tests.labs.fake_runner import FakeRunner

    result = driver.grade(lab, REF_CODE[0], FakeRunner(), seed=1)
    out = {"json": [], "FULL": [], "NORMAL": []}
    for _ in range(runs):
        t = time.perf_counter()
        data = result.model_dump(mode="json")
        result.model_dump_json()
        out["json"].append(time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as d:
        for sync in ("FULL", "NORMAL"):
            db = Database(f"sqlite:///{d}/{sync}.db")
            db.init()
            with db.session() as s:
                from server.db import Student
                s.add(Student(id="bench", name="b", token_hash=sync))
                s.commit()
            for i in range(runs):
                with db.session() as s:
                    s.connection().exec_driver_sql(f"PRAGMA synchronous={sync}")
                    t = time.perf_counter()
                    s.add(Submission(id=f"{sync}{i}", lab_id=lab.id, student_id="bench",
                                     code=REF_CODE[0], status="graded", score=1,
                                     max_score=1, result=data, created_at=result.created_at))
                    s.commit()
                    out[sync].append(time.perf_counter() - t)
            db.engine.dispose()
    return out


def profile_http(lab, runs: int) -> dict:
    """POST → 201 against the real server (uvicorn in a subprocess, as served) whose runner
    is in-process: what HTTP, auth, admission, the queue hand-off and storage add."""
    import httpx

    sys.path.insert(0, str(ROOT / "tests" / "bench"))
    from bench_grading import start_server

    out = {"post": [], "grading": []}
    with tempfile.TemporaryDirectory() as d:
        proc, base = start_server("inproc", d)
        try:
            with httpx.Client(base_url=base, timeout=30) as c:
                token = c.post("/api/students", json={"name": "b"}).json()["token"]
                h = {"Authorization": f"Bearer {token}"}
                for i in range(runs + 3):
                    t = time.perf_counter()
                    r = c.post(f"/api/labs/{lab.id}/submissions", json={"code": REF_CODE[0]},
                               headers=h)
                    dt = time.perf_counter() - t
                    assert r.status_code == 201, r.text
                    if i >= 3:
                        out["post"].append(dt)
                        out["grading"].append(r.json()["execution_time"])
        finally:
            proc.terminate()
            proc.wait(10)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--lab", default="mean-vs-mode")
    args = ap.parse_args()
    from server.labs.registry import Registry
    reg = Registry()
    reg.load_all()
    lab = reg.get(args.lab)
    REF_CODE[0] = (ROOT / "labs" / args.lab / "reference.py").read_text()
    print(f"lab {args.lab} · {args.runs} submissions one at a time · load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (a shared machine)")
    sb = profile_sandbox(lab, args.runs)
    st = profile_storage(lab, args.runs)
    ht = profile_http(lab, args.runs)
    p = sb["phases"]
    http_only = [a - b for a, b in zip(ht["post"], ht["grading"])]
    rows = [
        ("zygote fork (round trip)", med(p["fork"]), "parent + zygote"),
        ("confine + hello", med(p["hello"]), "child"),
        ("vet (/proc)", med(p["vet"]), "parent"),
        ("load code", med(p["load"]), "child"),
        ("hidden tests (calls + decode)", med(p["tests"]), "parent + child"),
        ("close (kill, fds)", med(p["close"]), "parent; exit in kernel"),
        ("result JSON", med(st["json"]), "parent"),
        ("SQLite commit, FULL", med(st["FULL"]), "parent (fsync)"),
        ("SQLite commit, NORMAL", med(st["NORMAL"]), "parent"),
        ("HTTP, auth, queue, storage", med(http_only), "server (uvicorn, as served)"),
    ]
    print(f"\n  {'phase':34s} {'wall p50':>9s}   where")
    for name, ms, where in rows:
        print(f"  {name:34s} {ms:7.2f} ms   {where}")
    print(f"  {'grade() total (sandbox)':34s} {med(p['total']):7.2f} ms")
    print(f"\n  CPU per submission: parent {med(sb['parent_cpu']):.2f} ms (all threads) · child "
          f"{med(sb['child_cpu']):.2f} ms (rusage, includes its exit) · zygote "
          f"{med(p['zygote_cpu']):.2f} ms (fork + reap; clock ticks of 10 ms, a mean of "
          f"{1e3 * statistics.mean(p['zygote_cpu']):.2f} ms)")
    if sb["layers"]:
        worst = sorted(((med(v), k) for k, v in sb["layers"].items()), reverse=True)[:6]
        print("  slowest layers (child-reported): " + ", ".join(f"{k} {v:.2f} ms" for v, k in worst))


if __name__ == "__main__":
    main()
