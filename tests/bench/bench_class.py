"""Benchmark (not a test): a class of 300 students on one server, SPEC §10 class row.

    .venv/bin/python tests/bench/bench_class.py [--students 300] [--window 60] [--class-mode]

Starts a real ``lecture serve`` (subprocess, temp data dir, the sandboxed grader; with
``--dev-grader`` so it also runs where a sandbox layer is missing) and within one minute
has every simulated student join, open each chapter, answer every quiz and submit each lab
(the reference solution). Each student starts at a random moment of the window and spaces
its requests like a fast reader. Meanwhile an instructor polls the dashboard's endpoints
every two seconds. Printed: p50 / p99 / max per endpoint, errors, and the same endpoints'
latency on the idle server measured first in the same run (the machine's baseline).

Every student connects from its own loopback address (127.0.x.y), as from its own laptop,
so the server's per-address limits apply as they would in a classroom; all else is as served. Targets: p99 ≤ 200 ms for every
endpoint but grading, no error.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
TOKEN = "bench-instructor-token"
LABS = ("dagger-aggregate", "mean-vs-mode", "gail-reward")
INSTRUCTOR_PATHS = {"instructor students": "/api/instructor/students",
                    "instructor quizzes": "/api/instructor/quizzes",
                    "instructor live": "/api/instructor/live",
                    "instructor submissions": "/api/instructor/submissions?limit=50",
                    "instructor gradebook": "/api/instructor/gradebook.csv"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stats:
    def __init__(self) -> None:
        self.times: dict[str, list[float]] = defaultdict(list)
        self.errors: dict[str, list[str]] = defaultdict(list)
        self.refused: dict[str, int] = defaultdict(int)

    async def call(self, client: httpx.AsyncClient, label: str, method: str, path: str,
                   ok=(200, 201), **kw) -> httpx.Response | None:
        t0 = time.perf_counter()
        try:
            r = await client.request(method, path, **kw)
        except httpx.HTTPError as e:
            self.errors[label].append(f"{type(e).__name__}: {e}")
            return None
        self.times[label].append((time.perf_counter() - t0) * 1000)
        if r.status_code not in ok:
            self.errors[label].append(f"{r.status_code}: {r.text[:160]}")
        return r

    def table(self, title: str) -> None:
        print(f"\n{title}")
        print(f"  {'endpoint':28s} {'n':>6s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'errors':>7s} {'429s':>5s}")
        for label in sorted(set(self.times) | set(self.errors)):
            t = sorted(self.times.get(label, []))
            if t:
                p50 = statistics.median(t)
                p99 = t[min(len(t) - 1, int(round(0.99 * (len(t) - 1))))]
                print(f"  {label:28s} {len(t):6d} {p50:8.1f} {p99:8.1f} {t[-1]:8.1f} "
                      f"{len(self.errors.get(label, [])):7d} {self.refused.get(label, 0):5d}")
            else:
                print(f"  {label:28s} {0:6d} {'-':>8s} {'-':>8s} {'-':>8s} {len(self.errors[label]):7d}")
        for label, errs in self.errors.items():
            for e in errs[:2]:
                print(f"    {label}: {e}")


async def student(i: int, base: str, stats: Stats, window: float, quizzes: list[dict],
                  codes: dict[str, str], join_code: str | None, rng: random.Random) -> None:
    await asyncio.sleep(rng.uniform(0, window * 0.75))
    # each student from its own loopback address, as from its own laptop (the server's
    # per-address limits then apply per student, as in a classroom without NAT)
    transport = httpx.AsyncHTTPTransport(local_address=f"127.0.{1 + i // 250}.{2 + i % 250}")
    async with httpx.AsyncClient(base_url=base, timeout=60, transport=transport,
                                 limits=httpx.Limits(keepalive_expiry=2)) as c:
        body = {"name": f"Student {i}"} | ({"join_code": join_code} if join_code else {})
        r = await stats.call(c, "POST /api/students", "POST", "/api/students", json=body)
        if r is None or r.status_code != 201:
            return
        c.headers["Authorization"] = f"Bearer {r.json()['token']}"
        pause = lambda: asyncio.sleep(rng.uniform(0.05, 0.4))  # noqa: E731 - a fast reader
        await stats.call(c, "GET /api/me", "GET", "/api/me")
        for ch in range(10):
            await stats.call(c, "GET /api/chapters/{id}", "GET", f"/api/chapters/{ch}")
            await pause()
            quiz = next((q for q in quizzes if q["chapter"] == ch), None)
            if quiz:
                await stats.call(c, "POST quiz answer", "POST", f"/api/quizzes/{quiz['id']}/answers",
                                 json={"choice": rng.randrange(len(quiz["choices"]))})
            for lab, lab_ch in zip(LABS, (2, 3, 6)):
                if lab_ch == ch and lab in codes:
                    # a refused submission (429: the grader's queue is full) is sent again after
                    # Retry-After, as a student would; refusals are counted apart from errors
                    for _ in range(8):
                        r = await stats.call(c, f"POST submit {lab}", "POST",
                                             f"/api/labs/{lab}/submissions",
                                             json={"code": codes[lab]}, ok=(201, 429))
                        if r is None or r.status_code != 429:
                            break
                        stats.refused[f"POST submit {lab}"] += 1
                        await asyncio.sleep(float(r.headers.get("retry-after", "1")))
                    else:
                        stats.errors[f"POST submit {lab}"].append("refused 8 times")
        await stats.call(c, "GET /api/me", "GET", "/api/me")


async def instructor(base: str, stats: Stats, stop: asyncio.Event, every: float = 2.0) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=60, limits=httpx.Limits(keepalive_expiry=1),
                                 headers={"Authorization": f"Bearer {TOKEN}"}) as c:
        while not stop.is_set():
            for label, path in INSTRUCTOR_PATHS.items():
                await stats.call(c, label, "GET", path)
            try:
                await asyncio.wait_for(stop.wait(), every)
            except asyncio.TimeoutError:
                pass


async def run(args, base: str) -> None:
    from tests.labs.conftest import source
    codes = {lab: source(lab, "reference.py") for lab in args.labs.split(",") if lab}
    async with httpx.AsyncClient(base_url=base, timeout=60) as c:
        quizzes = (await c.get("/api/quizzes")).json()
        join_code = None
        if args.class_mode:
            join_code = (await c.get("/api/instructor/join-code",
                                     headers={"Authorization": f"Bearer {TOKEN}"})).json()["join_code"]
        # the idle baseline, same run: one student and the instructor endpoints, 20 times each
        idle = Stats()
        r = await c.post("/api/students", json={"name": "Baseline"} | ({"join_code": join_code} if join_code else {}))
        h = {"Authorization": f"Bearer {r.json()['token']}"}
        for _ in range(20):
            await idle.call(c, "GET /api/chapters/{id}", "GET", "/api/chapters/3", headers=h)
            await idle.call(c, "GET /api/me", "GET", "/api/me", headers=h)
            await idle.call(c, "POST quiz answer", "POST", "/api/quizzes/q0/answers", json={"choice": 0}, headers=h)
            for label, path in INSTRUCTOR_PATHS.items():
                await idle.call(c, label, "GET", path, headers={"Authorization": f"Bearer {TOKEN}"})
    idle.table("Idle server (baseline, same run)")

    stats = Stats()
    stop = asyncio.Event()
    rng = random.Random(0)
    t0 = time.perf_counter()
    watcher = asyncio.create_task(instructor(base, stats, stop))
    tasks = [asyncio.create_task(student(i, base, stats, args.window, quizzes, codes, join_code,
                                         random.Random(rng.random()))) for i in range(args.students)]
    done, pending = await asyncio.wait(tasks, timeout=args.window + args.grace)
    for t in pending:
        t.cancel()
    if pending:
        print(f"\n{len(pending)} of {args.students} students had not finished "
              f"{args.window + args.grace:g} s after the start (cut off)")
    elapsed = time.perf_counter() - t0
    stop.set()
    await watcher
    stats.table(f"{args.students} students in {elapsed:.1f} s (window {args.window:g} s)")
    total_errors = sum(len(e) for e in stats.errors.values())
    worst = max((sorted(t)[min(len(t) - 1, int(round(0.99 * (len(t) - 1))))], label)
                for label, t in stats.times.items() if not label.startswith("POST submit"))
    print(f"\nerrors: {total_errors} (target 0); worst p99 outside grading: {worst[0]:.1f} ms "
          f"({worst[1]}; target ≤ 200 ms)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--students", type=int, default=300)
    p.add_argument("--window", type=float, default=60.0)
    p.add_argument("--class-mode", action="store_true")
    p.add_argument("--grace", type=float, default=120.0,
                   help="seconds after the window before unfinished students are cut off")
    p.add_argument("--labs", default=",".join(LABS),
                   help="labs each student submits to (comma-separated; default all three)")
    args = p.parse_args()
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "LECTURE_INSTRUCTOR_TOKEN": TOKEN}
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--data-dir", tmp,
               "--no-train", "--no-viser", "--dev-grader"] + (["--class-mode"] if args.class_mode else [])
        log = open(Path(tmp) / "server.log", "wb")
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if httpx.get(f"{base}/healthz", timeout=2).json()["grader"].get("available"):
                        break
                except (httpx.HTTPError, ValueError, KeyError):
                    pass
                if proc.poll() is not None or time.monotonic() > deadline:
                    print((Path(tmp) / "server.log").read_text()[-3000:])
                    return 1
                time.sleep(0.3)
            print(f"server up (cpu count {os.cpu_count()}; the machine is shared, see the baseline)")
            asyncio.run(run(args, base))
        finally:
            text = (Path(tmp) / "server.log").read_text(errors="replace")
            if "Traceback" in text:
                print("\nserver tracebacks (first 3):")
                for chunk in text.split("Traceback")[1:4]:
                    lines = [l for l in chunk.splitlines() if not l.startswith("INFO")]
                    print("Traceback ...\n" + "\n".join(lines[-14:]))
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
    return 0


if __name__ == "__main__":
    sys.exit(main())
