"""Benchmark (not a test): a class of 300 students on one server, SPEC §10 class row.

    .venv/bin/python tests/bench/bench_class.py [--students 300] [--window 60] [--class-mode]
        [--dev-grader] [--sims] [--profile OUT] [--json]

Starts a real ``lecture serve`` (subprocess, temp data dir, the test model cache, the
sandboxed grader; ``--dev-grader`` where a sandbox layer is missing). Every simulated student
joins at a random moment of the window (its own token, from its own loopback address
127.0.x.y as from its own laptop, so the per-address limits apply as in a classroom), then
reads the lecture as the pages do: for each chapter the page, ``GET /api/chapters/{id}``
(records the visit), ``GET /api/me`` (the progress marks), with ``--sims`` a short run of the
chapter's first sim (records the run: connect, ``ready``, ``reset``, ``run``, a few frames),
the chapter's quiz answer, and the lab (instructions, then a submission of the reference solution, sent
again after ``Retry-After`` when the grader's queue refuses it). Meanwhile an instructor keeps
the dashboard open: the page, then every endpoint it polls, every two seconds.

Printed: p50 / p99 / max / errors per endpoint beside the same endpoints on the idle server
(measured first, same run: the machine's baseline), the server's CPU time per request, the
load average. Target (SPEC §10): p99 ≤ 200 ms for every endpoint but grading, no error.
``--profile OUT`` records the server with py-spy (raw folded stacks) during the class.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import httpx
import websockets

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sessions import SERVE_ENV, cpu_seconds, free_port  # noqa: E402

TOKEN = "bench-instructor-token"
MODELS = Path(os.environ.get("LECTURE_TEST_MODELS", ROOT / ".cache" / "test-models"))
INSTRUCTOR_PATHS = {"GET /instructor (page)": "/instructor",
                    "instructor live": "/api/instructor/live",
                    "instructor students": "/api/instructor/students",
                    "instructor quizzes": "/api/instructor/quizzes",
                    "instructor submissions": "/api/instructor/submissions?limit=50",
                    "instructor gradebook": "/api/instructor/gradebook.csv"}
#: frames a student watches of each sim run (about half a second at 30 fps)
FRAMES = 15
TARGET_MS = 200.0
#: seconds a request may take before it counts as an error
TIMEOUT = 60.0


def host_port(base: str) -> tuple[str, int]:
    host, _, port = base.removeprefix("http://").partition(":")
    return host, int(port)


def is_grading(label: str) -> bool:
    return label.startswith("POST submit")


def pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p * (len(xs) - 1))))] if xs else float("nan")


class Http:
    """A small HTTP/1.1 keep-alive client over asyncio streams: one per simulated browser.

    httpx costs milliseconds of CPU a request; 300 students in one process then measure the
    client, not the server, on a shared 2-core machine. This costs a tenth of that. Like a
    browser it drops a connection idle for ``IDLE`` seconds (before the server's 5 s)."""

    IDLE = 2.0

    def __init__(self, host: str, port: int, local: str | None = None) -> None:
        self.host, self.port, self.local = host, port, local
        self.headers: dict[str, str] = {}
        self._conn: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None
        self._used = 0.0

    async def _connection(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self._conn is not None and time.monotonic() - self._used > self.IDLE:
            await self.aclose()
        if self._conn is None:
            self._conn = await asyncio.open_connection(
                self.host, self.port, local_addr=(self.local, 0) if self.local else None)
        return self._conn

    async def request(self, method: str, path: str, json_body: object = None,
                      headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
        body = b"" if json_body is None else json.dumps(json_body).encode()
        head = {"Host": f"{self.host}:{self.port}", "Accept": "*/*", **self.headers,
                **(headers or {}), "Content-Length": str(len(body))}
        if json_body is not None:
            head["Content-Type"] = "application/json"
        raw = (f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in head.items())
               + "\r\n").encode() + body
        reader, writer = await self._connection()
        try:
            writer.write(raw)
            status_line = await reader.readline()
            if not status_line:
                raise ConnectionError("server disconnected without sending a response")
            status = int(status_line.split()[1])
            got: dict[str, str] = {}
            while (line := await reader.readline()) not in (b"\r\n", b""):
                k, _, v = line.decode("latin-1").partition(":")
                got[k.strip().lower()] = v.strip()
            if got.get("transfer-encoding") == "chunked":
                data = b""
                while (size := int((await reader.readline()).split(b";")[0], 16)):
                    data += await reader.readexactly(size + 2)
                    data = data[:-2]
                await reader.readline()
            else:
                data = await reader.readexactly(int(got.get("content-length", "0")))
        except BaseException:
            await self.aclose()
            raise
        self._used = time.monotonic()
        if got.get("connection") == "close":
            await self.aclose()
        return status, got, data

    async def aclose(self) -> None:
        if self._conn is not None:
            self._conn[1].close()
            self._conn = None


class Stats:
    def __init__(self) -> None:
        self.times: dict[str, list[float]] = defaultdict(list)
        self.errors: dict[str, list[str]] = defaultdict(list)
        self.refused: dict[str, int] = defaultdict(int)

    def add(self, label: str, seconds: float) -> None:
        self.times[label].append(seconds * 1000)

    async def call(self, client: Http, label: str, method: str, path: str, ok=(200, 201),
                   json_body: object = None, headers: dict[str, str] | None = None
                   ) -> tuple[int, dict[str, str], bytes] | None:
        t0 = time.perf_counter()
        try:
            r = await asyncio.wait_for(client.request(method, path, json_body, headers), TIMEOUT)
        except (OSError, ValueError, asyncio.IncompleteReadError, asyncio.TimeoutError) as e:
            self.errors[label].append(f"{type(e).__name__}: {e}")
            return None
        self.add(label, time.perf_counter() - t0)
        if r[0] not in ok:
            self.errors[label].append(f"{r[0]}: {r[2][:160]!r}")
        return r

    def summary(self) -> dict[str, dict]:
        return {label: {"n": len(self.times.get(label, [])),
                        "p50_ms": pct(self.times.get(label, []), 0.5),
                        "p99_ms": pct(self.times.get(label, []), 0.99),
                        "max_ms": max(self.times.get(label, []), default=float("nan")),
                        "errors": len(self.errors.get(label, [])),
                        "refused": self.refused.get(label, 0)}
                for label in sorted(set(self.times) | set(self.errors))}


def table(title: str, stats: Stats, idle: Stats | None = None) -> None:
    s, b = stats.summary(), idle.summary() if idle else {}
    print(f"\n{title}")
    print(f"  {'endpoint':30s} {'n':>5s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} "
          f"{'errors':>6s} {'429s':>5s}" + ("  idle p50 / p99" if idle else ""))
    for label, r in s.items():
        base = b.get(label)
        mark = "" if is_grading(label) or not idle else \
            ("  ok" if r["p99_ms"] <= TARGET_MS and not r["errors"] else "  MISSED")
        print(f"  {label:30s} {r['n']:5d} {r['p50_ms']:8.1f} {r['p99_ms']:8.1f} {r['max_ms']:8.1f} "
              f"{r['errors']:6d} {r['refused']:5d}"
              + (f"  {base['p50_ms']:6.1f} / {base['p99_ms']:6.1f}" if base else
                 ("  " + " " * 15 if idle else "")) + mark)
    for label, errs in stats.errors.items():
        for e in errs[:2]:
            print(f"    {label}: {e}")


async def sim_run(base: str, sim: str, token: str, stats: Stats) -> None:
    """One short run of a sim as the widget does it: connect, ready, reset, run, FRAMES frames."""
    url = base.replace("http", "ws", 1) + f"/ws/sims/{sim}?frames=delta&token={token}"
    t0 = time.perf_counter()
    try:
        async with websockets.connect(url, max_size=2**22, open_timeout=60) as ws:
            while json.loads(await asyncio.wait_for(ws.recv(), 60))["type"] != "ready":
                pass
            stats.add("WS sim connect → ready", time.perf_counter() - t0)
            await ws.send(json.dumps({"type": "reset"}))
            await ws.send(json.dumps({"type": "run", "fps": 30}))
            t_run, frames = time.perf_counter(), 0
            while frames < FRAMES:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 60))
                if msg["type"] == "frame":
                    if frames == 0:
                        stats.add("WS sim run → first frame", time.perf_counter() - t_run)
                    frames += 1
                elif msg["type"] == "error":
                    stats.errors["WS sim run → first frame"].append(str(msg)[:160])
                    return
                elif msg["type"] == "done":
                    break
    except Exception as e:  # noqa: BLE001 — a failed socket is a result
        stats.errors["WS sim connect → ready"].append(f"{sim}: {e!r}"[:160])


async def submit(c: Http, lab: str, code: str, stats: Stats) -> None:
    """A submission, sent again after Retry-After when refused (429: the grader's queue is full),
    as a student would; refusals are counted apart from errors."""
    label = f"POST submit {lab}"
    for _ in range(8):
        r = await stats.call(c, label, "POST", f"/api/labs/{lab}/submissions",
                             json_body={"code": code}, ok=(201, 429))
        if r is None or r[0] != 429:
            return
        stats.refused[label] += 1
        await asyncio.sleep(float(r[1].get("retry-after", "1")))
    stats.errors[label].append("refused 8 times")


async def student(i: int, base: str, stats: Stats, args, course: dict, rng: random.Random,
                  start_at: float) -> None:
    await asyncio.sleep(max(0.0, start_at - time.perf_counter()))
    c = Http(*host_port(base), local=f"127.0.{1 + i // 250}.{2 + i % 250}")
    try:
        await stats.call(c, "GET / (page)", "GET", "/")
        body = {"name": f"Student {i}"} | ({"join_code": course["join"]} if course["join"] else {})
        r = await stats.call(c, "POST /api/students", "POST", "/api/students", json_body=body)
        if r is None or r[0] != 201:
            return
        token = json.loads(r[2])["token"]
        c.headers["Authorization"] = f"Bearer {token}"
        pause = lambda: asyncio.sleep(rng.uniform(0.05, 0.4))  # noqa: E731 - a fast reader
        for ch in course["chapters"]:
            await stats.call(c, "GET /chapters/{id} (page)", "GET", f"/chapters/{ch['id']}")
            await stats.call(c, "GET /api/chapters/{id}", "GET", f"/api/chapters/{ch['id']}")
            await stats.call(c, "GET /api/me", "GET", "/api/me")
            await pause()
            sims = [s for s in ch["sims"] if s not in args.skip_sims]
            if sims and args.sims:
                await sim_run(base, sims[0], token, stats)
            quiz = course["quizzes"].get(ch["quiz"])
            if quiz:
                await stats.call(c, "POST quiz answer", "POST", f"/api/quizzes/{quiz['id']}/answers",
                                 json_body={"choice": rng.randrange(len(quiz["choices"]))})
                await pause()
            lab = ch["lab"]
            if lab and lab in course["codes"]:
                await stats.call(c, "GET /api/labs/{id}", "GET", f"/api/labs/{lab}")
                await submit(c, lab, course["codes"][lab], stats)
        await stats.call(c, "GET /api/me", "GET", "/api/me")
    finally:
        await c.aclose()


async def instructor(base: str, stats: Stats, stop: asyncio.Event, every: float = 2.0) -> None:
    c = Http(*host_port(base))
    c.headers["Authorization"] = f"Bearer {TOKEN}"
    try:
        while not stop.is_set():
            for label, path in INSTRUCTOR_PATHS.items():
                await stats.call(c, label, "GET", path)
            try:
                await asyncio.wait_for(stop.wait(), every)
            except asyncio.TimeoutError:
                pass
    finally:
        await c.aclose()


async def idle_baseline(base: str, course: dict, args, rounds: int = 15) -> Stats:
    """The same endpoints, one request at a time, on the otherwise idle server."""
    idle = Stats()
    ins = {"Authorization": f"Bearer {TOKEN}"}
    c = Http(*host_port(base))
    try:
        body = {"name": "Baseline"} | ({"join_code": course["join"]} if course["join"] else {})
        r = await idle.call(c, "POST /api/students", "POST", "/api/students", json_body=body)
        assert r is not None and r[0] == 201, r
        token = json.loads(r[2])["token"]
        h = {"Authorization": f"Bearer {token}"}
        ch = next(ch for ch in course["chapters"]
                  if set(ch["sims"]) - set(args.skip_sims) and ch["quiz"])
        quiz = course["quizzes"][ch["quiz"]]
        lab = next(iter(course["codes"]), None)
        for k in range(rounds):
            await idle.call(c, "GET / (page)", "GET", "/")
            await idle.call(c, "GET /chapters/{id} (page)", "GET", f"/chapters/{ch['id']}")
            await idle.call(c, "GET /api/chapters/{id}", "GET", f"/api/chapters/{ch['id']}", headers=h)
            await idle.call(c, "GET /api/me", "GET", "/api/me", headers=h)
            await idle.call(c, "POST quiz answer", "POST", f"/api/quizzes/{quiz['id']}/answers",
                            json_body={"choice": 0}, headers=h)
            if args.sims:
                sim = next(s for s in ch["sims"] if s not in args.skip_sims)
                await sim_run(base, sim, token, idle)
            if lab and k < 5:
                await idle.call(c, "GET /api/labs/{id}", "GET", f"/api/labs/{lab}", headers=h)
                c.headers.update(h)
                await submit(c, lab, course["codes"][lab], idle)
                del c.headers["Authorization"]
            for label, path in INSTRUCTOR_PATHS.items():
                await idle.call(c, label, "GET", path, headers=ins)
    finally:
        await c.aclose()
    return idle


async def cpu_per_endpoint(base: str, course: dict, pid: int, rounds: int) -> dict[str, float]:
    """The server's CPU time per request of each endpoint of the class's mix, ``rounds``
    requests one at a time (everything the process does for them: HTTP, the app, its worker
    threads, the access log). Registrations, quiz answers and first visits use fresh students
    from their own address, so no limit refuses them and every visit is a new one."""
    c = Http(*host_port(base), local="127.0.250.2")
    ins = {"Authorization": f"Bearer {TOKEN}"}
    chapters = course["chapters"]
    ch = next(ch for ch in chapters if ch["quiz"])
    quiz = course["quizzes"][ch["quiz"]]
    body = {"name": "CPU"} | ({"join_code": course["join"]} if course["join"] else {})
    tokens: list[str] = []
    out: dict[str, float] = {}

    async def measure(label: str, calls: list[tuple]) -> None:
        cpu0 = cpu_seconds(pid)
        for method, path, json_body, headers in calls:
            status, _, data = await c.request(method, path, json_body, headers)
            if status not in (200, 201):
                raise RuntimeError(f"{label}: {status} {data[:160]!r}")
            if label == "POST /api/students":
                tokens.append(json.loads(data)["token"])
        out[label] = (cpu_seconds(pid) - cpu0) / len(calls) * 1000

    def auth(token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}

    try:
        await measure("GET / (page)", [("GET", "/", None, None)] * rounds)
        await measure("POST /api/students", [("POST", "/api/students", body, None)] * rounds)
        await measure("GET /chapters/{id} (page)",
                      [("GET", f"/chapters/{ch['id']}", None, None)] * rounds)
        first = [("GET", f"/api/chapters/{x['id']}", None, auth(t))
                 for t in tokens for x in chapters][:rounds]
        await measure("GET /api/chapters/{id} (first visit)", first)
        await measure("GET /api/chapters/{id} (again)", first)
        await measure("GET /api/me", [("GET", "/api/me", None, auth(tokens[0]))] * rounds)
        answers = [("POST", f"/api/quizzes/{quiz['id']}/answers", {"choice": k % 2}, auth(t))
                   for t in tokens for k in range(20)][:rounds]
        await measure("POST quiz answer", answers)
        lab = next((x["lab"] for x in chapters if x["lab"]), None)
        if lab:
            await measure("GET /api/labs/{id}", [("GET", f"/api/labs/{lab}", None, None)] * rounds)
        for label, path in INSTRUCTOR_PATHS.items():
            await measure(label, [("GET", path, None, ins)] * max(10, rounds // 10))
    finally:
        await c.aclose()
    return out


def mix_average(cpu: dict[str, float], stats: Stats) -> float:
    """CPU per request averaged over the class's mix (each endpoint weighted by its count in
    the class run; the chapter's API call at its first-visit cost), grading left out."""
    weights = {label: len(t) for label, t in stats.times.items() if not is_grading(label)}
    cost = {**cpu, "GET /api/chapters/{id}": cpu.get("GET /api/chapters/{id} (first visit)", 0.0)}
    known = {k: n for k, n in weights.items() if k in cost}
    return sum(cost[k] * n for k, n in known.items()) / max(1, sum(known.values()))


async def load_course(base: str, args) -> dict:
    from tests.labs.conftest import source
    async with httpx.AsyncClient(base_url=base, timeout=60) as c:
        chapters = (await c.get("/api/chapters")).json()
        quizzes = {q["id"]: q for q in (await c.get("/api/quizzes")).json()}
        join = None
        if args.class_mode:
            join = (await c.get("/api/instructor/join-code",
                                headers={"Authorization": f"Bearer {TOKEN}"})).json()["join_code"]
    labs = [lab for lab in args.labs.split(",") if lab]
    return {"chapters": chapters, "quizzes": quizzes, "join": join,
            "codes": {lab: source(lab, "reference.py") for lab in labs}}


async def run(args, base: str, pid: int) -> dict:
    course = await load_course(base, args)
    idle = await idle_baseline(base, course, args)
    table("Idle server (baseline, same run)", idle)
    cpu_each: dict[str, float] = {}
    if args.cpu_rounds:
        load_cpu = os.getloadavg()[0]
        cpu_each = await cpu_per_endpoint(base, course, pid, args.cpu_rounds)
        print(f"\nServer CPU per request, one at a time ({args.cpu_rounds} each, instructor "
              f"{max(10, args.cpu_rounds // 10)}; load average {load_cpu:.1f})")
        for label, ms in cpu_each.items():
            print(f"  {label:40s} {ms:6.2f} ms")

    stats = Stats()
    stop = asyncio.Event()
    rng = random.Random(0)
    profiler = None
    if args.profile:
        profiler = subprocess.Popen([str(Path(sys.executable).parent / "py-spy"), "record",
                                     "--pid", str(pid), "--format", "raw", "--rate", "50",
                                     "--output", args.profile, "--nonblocking"]
                                    + (["--gil"] if args.profile_gil else []),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cpu0, load0 = cpu_seconds(pid), os.getloadavg()[0]
    t0 = time.perf_counter()
    watcher = asyncio.create_task(instructor(base, stats, stop))
    tasks = [asyncio.create_task(student(i, base, stats, args, course, random.Random(rng.random()),
                                         t0 + rng.uniform(0, args.window)))
             for i in range(args.students)]
    done, pending = await asyncio.wait(tasks, timeout=args.window + args.grace)
    for t in pending:
        t.cancel()
    if pending:
        print(f"\n{len(pending)} of {args.students} students had not finished "
              f"{args.window + args.grace:g} s after the start (cut off)")
    elapsed = time.perf_counter() - t0
    stop.set()
    await watcher
    cpu = cpu_seconds(pid) - cpu0
    if profiler is not None:
        profiler.send_signal(signal.SIGINT)
        profiler.wait(60)
    requests = sum(len(t) for t in stats.times.values())
    table(f"{args.students} students in {elapsed:.1f} s (window {args.window:g} s)", stats, idle)
    summary = stats.summary()
    outside = {k: v for k, v in summary.items() if not is_grading(k)}
    worst = max(outside.items(), key=lambda kv: kv[1]["p99_ms"])
    grading = [t for k, ts in stats.times.items() if is_grading(k) for t in ts]
    errors = sum(v["errors"] for v in summary.values()) + len(pending)
    load = os.getloadavg()[0]
    print(f"\nserver CPU: {cpu:.1f} s over {elapsed:.0f} s ({cpu / elapsed * 100:.0f} % of one "
          f"core), {cpu / max(1, requests) * 1000:.2f} ms per request ({requests} requests); "
          f"load average {load0:.1f} → {load:.1f} on {os.cpu_count()} CPUs")
    if cpu_each:
        print(f"CPU per request over the class's mix (one at a time, weighted by the counts "
              f"above): {mix_average(cpu_each, stats):.2f} ms")
    print(f"errors: {errors} (target 0); worst p99 outside grading: {worst[1]['p99_ms']:.1f} ms "
          f"({worst[0]}; target ≤ {TARGET_MS:g} ms); grading p50 {pct(grading, 0.5):.0f} ms, "
          f"p99 {pct(grading, 0.99):.0f} ms over {len(grading)}")
    met = errors == 0 and worst[1]["p99_ms"] <= TARGET_MS
    print(f"target (p99 ≤ {TARGET_MS:g} ms every endpoint but grading, no error): "
          f"{'met' if met else 'NOT met'}")
    idle_outside = [v["p99_ms"] for k, v in idle.summary().items() if not is_grading(k)]
    return {"students": args.students, "window_s": args.window, "elapsed_s": elapsed,
            "worst_p99_ms": worst[1]["p99_ms"], "worst_endpoint": worst[0], "errors": errors,
            "cut_off": len(pending), "grading_p50_ms": pct(grading, 0.5),
            "grading_p99_ms": pct(grading, 0.99), "idle_worst_p99_ms": max(idle_outside),
            "server_cpu_ms_per_request": cpu / max(1, requests) * 1000,
            "load_average": [load0, load], "endpoints": summary, "met": met,
            "cpu_ms_per_request": cpu_each,
            "cpu_ms_mix": mix_average(cpu_each, stats) if cpu_each else None}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--students", type=int, default=300)
    p.add_argument("--window", type=float, default=60.0, help="seconds over which students join")
    p.add_argument("--class-mode", action="store_true")
    p.add_argument("--dev-grader", action="store_true",
                   help="the grader without the full sandbox (a machine missing a layer)")
    p.add_argument("--sims", action="store_true",
                   help="each student also runs each chapter's first sim briefly (records the "
                        "run); off by default: SPEC §10's class row is joining, quizzes and labs, "
                        "the sims rows measure the sessions")
    p.add_argument("--skip-sims", type=lambda v: [s for s in v.split(",") if s], default=["gail"],
                   help="sims the students do not run (default gail: SPEC §10 sizes it at 20 "
                        "sessions, the sims row measures it; '' runs every sim)")
    p.add_argument("--grace", type=float, default=120.0,
                   help="seconds after the window before unfinished students are cut off")
    p.add_argument("--labs", default="dagger-aggregate,mean-vs-mode,gail-reward",
                   help="labs each student submits to (comma-separated; default all three)")
    p.add_argument("--profile", help="py-spy raw output file for the class phase")
    p.add_argument("--profile-gil", action="store_true",
                   help="profile only the thread holding the GIL (what the event loop waits on)")
    p.add_argument("--json", action="store_true", help="end with a JSON line of the figures")
    p.add_argument("--access-log", action=argparse.BooleanOptionalAction, default=None,
                   help="pass --access-log / --no-access-log to the server (default: its own)")
    p.add_argument("--cpu-rounds", type=int, default=200,
                   help="requests per endpoint for the server's CPU per request, one at a time "
                        "before the class (0: skip)")
    args = p.parse_args()
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        if MODELS.is_dir():
            shutil.copytree(MODELS, Path(tmp) / "models")
        env = {**os.environ, **SERVE_ENV, "LECTURE_INSTRUCTOR_TOKEN": TOKEN}
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--data-dir", tmp,
               "--no-train", "--no-viser"] + (["--class-mode"] if args.class_mode else []) \
            + (["--dev-grader"] if args.dev_grader else []) \
            + ([] if args.access_log is None else
               ["--access-log" if args.access_log else "--no-access-log"])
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
            print(f"server up ({os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
                  f"the machine is shared: read against the idle baseline)")
            result = asyncio.run(run(args, base, proc.pid))
        finally:
            text = (Path(tmp) / "server.log").read_text(errors="replace")
            if "Traceback" in text:
                print("\nserver tracebacks (first 3):")
                for chunk in text.split("Traceback")[1:4]:
                    lines = [line for line in chunk.splitlines() if not line.startswith("INFO")]
                    print("Traceback ...\n" + "\n".join(lines[-14:]))
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
            log.close()
    if args.json:
        print("JSON " + json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
