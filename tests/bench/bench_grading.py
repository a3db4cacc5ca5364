"""Benchmark (not a test): lab grading over HTTP, 16 concurrent clients, SPEC §10.

    .venv/bin/python tests/bench/bench_grading.py [--clients 16] [--per-client 40]
                                                  [--baseline-per-client 8] [--lab mean-vs-mode]
                                                  [--rate 2]   # paced clients (per second each)

Starts the real app in a subprocess (uvicorn on 127.0.0.1, a free port, a temp data dir,
the real sandboxed grader), registers one student per client, and has every client POST the
lab's reference solution back to back (closed loop: the next POST leaves when the previous
answer arrives). Latency is measured from POST to response; the server's own grading time
(``execution_time`` in each result) is reported beside it.

Then, in the same run, the same thing with the app's grader swapped for a runner that starts
a fresh ``python -c "import numpy ..."`` per submission (no zygote, no sandbox: the cheapest
honest alternative) — same HTTP path, same hidden tests, same storage — and prints the ratio.

The per-student rate limit (default 30 a minute) is raised for the run, since each client
submits far more often than a student may, and so are the per-address limits (every client
here shares 127.0.0.1); everything else is as served.
Targets (SPEC §10): p50 ≤ 30 ms, p99 ≤ 150 ms, ≥ 3× faster than the fresh-interpreter runner.
"""
from __future__ import annotations

import argparse
import asyncio
import random
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

# ---- the baseline runner: a fresh interpreter per submission ---------------------------------

FRESH_CHILD = r"""
import numpy, sys, os, struct
sys.path.insert(0, sys.argv[1])
from server.grader.protocol import decode_value, encode_value, read_frame, write_frame, loads, dumps, to_tree, from_tree
rfd, wfd = sys.stdin.fileno(), sys.stdout.fileno()
ns = {"__name__": "submission"}
exec(compile(read_frame(rfd, 1 << 20).decode(), "submission.py", "exec"), ns)
write_frame(wfd, dumps({"ok": True}))
while True:
    try:
        msg = loads(read_frame(rfd, 1 << 24))
    except Exception:
        break
    try:
        value = ns[msg["name"]](*from_tree(msg["args"]))
        write_frame(wfd, dumps({"ok": True, "value": to_tree(value)}))
    except Exception as e:
        write_frame(wfd, dumps({"ok": False, "message": f"{type(e).__name__}: {e}"}))
"""


class FreshChild:
    def __init__(self, proc):
        self.proc = proc

    def call(self, name, *args):
        from server.grader import StudentCodeError
        from server.grader.protocol import dumps, from_tree, loads, read_frame, to_tree, write_frame
        write_frame(self.proc.stdin.fileno(), dumps({"name": name, "args": to_tree(list(args))}))
        reply = loads(read_frame(self.proc.stdout.fileno(), 1 << 24, time.monotonic() + 5))
        if not reply["ok"]:
            raise StudentCodeError("exception", reply["message"])
        return from_tree(reply["value"])


class FreshProcessRunner:
    """Looks like server.grader.Grader: a new interpreter (importing numpy) per session."""

    def status(self):
        return {"available": True, "layers": {}, "reason": None, "dev_mode": True}

    def stop(self):
        pass

    @contextmanager
    def session(self, code: str):
        from server.grader.protocol import loads, read_frame, write_frame
        proc = subprocess.Popen([sys.executable, "-c", FRESH_CHILD, str(ROOT)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                env={"OPENBLAS_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
        try:
            write_frame(proc.stdin.fileno(), code.encode())
            loads(read_frame(proc.stdout.fileno(), 1 << 20, time.monotonic() + 10))
            yield FreshChild(proc)
        finally:
            proc.kill()
            proc.wait()


class InProcessRunner(FreshProcessRunner):
    """Diagnostic only (--runners inproc): student code exec'd in the server, no isolation —
    what HTTP + storage + the hidden tests cost with no process boundary at all."""

    @contextmanager
    def session(self, code: str):
        from tests.labs.fake_runner import FakeRunner
        with FakeRunner().session(code) as child:
            yield child


# ---- the server (subprocess) -----------------------------------------------------------------

def serve(port: int, data_dir: str, runner: str) -> None:
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(data_dir=Path(data_dir), train_on_startup=False, viser=False,
                        start_grader=(runner == "sandbox"), rate_limit_per_minute=1_000_000,
                        instructor_token="bench-instructor")
    app = create_app(settings)
    from server.labs.service import LabService
    try:  # every bench client shares 127.0.0.1: lift the per-address and wall-clock budgets
        app.state.lab_service = LabService(1_000_000, per_address=10_000, student_seconds=1e9,
                                           address_seconds=1e9)
    except TypeError:  # a service without them
        app.state.lab_service = LabService(1_000_000)
    if runner != "sandbox":
        inner = app.router.lifespan_context

        @asynccontextmanager
        async def lifespan(a):
            async with inner(a) as state:
                a.state.grader = FreshProcessRunner() if runner == "fresh" else InProcessRunner()
                yield state

        app.router.lifespan_context = lifespan
    import signal
    import threading

    def thread_names(*_):  # SIGUSR1: which thread is which, for CPU per thread from /proc
        with open(Path(data_dir) / "threads.json", "w") as f:
            json.dump({t.native_id: t.name for t in threading.enumerate()}, f)

    signal.signal(signal.SIGUSR1, thread_names)
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(runner: str, data_dir: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(port), data_dir, runner],
                            cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    return proc, wait_until_grading(proc, base, sandbox=runner == "sandbox")


def wait_until_grading(proc: subprocess.Popen, base: str, sandbox: bool = True) -> str:
    """Wait (≤ 120 s) until the server at ``base`` answers ``/healthz`` with its sandbox
    available (any answer, without ``sandbox``); kill ``proc`` and exit if it never does."""
    import httpx
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            health = httpx.get(f"{base}/healthz", timeout=2).json()
            if not sandbox or health["grader"].get("available"):
                return base
            if health["grader"].get("reason") not in (None, "not started"):
                raise SystemExit(f"grader unavailable: {health['grader']['reason']}")
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("server did not start")


# ---- the clients -----------------------------------------------------------------------------

class Connection:
    """One keep-alive HTTP/1.1 connection, as lean as a load generator should be: the clients
    share the server's two cores, and a full HTTP client library costs as much CPU per POST
    as a good part of the grading it measures (httpx ~4 ms here; this ~0.2 ms)."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post(self, path: str, body: bytes, token: str) -> tuple[int, dict]:
        if self.writer is None or self.writer.is_closing():
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        self.writer.write(
            f"POST {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nAuthorization: Bearer "
            f"{token}\r\nContent-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
            .encode() + body)
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = dict(line.split(": ", 1) for line in lines[1:] if ": " in line)
        length = int({k.lower(): v for k, v in headers.items()}.get("content-length", 0))
        data = await self.reader.readexactly(length)
        if {k.lower(): v for k, v in headers.items()}.get("connection", "").lower() == "close":
            self.writer.close()
        return status, json.loads(data) if data else {}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def tree_cpu(pid: int) -> float:
    """CPU seconds of ``pid`` and every process below it, the exited ones included (a
    zygote's reaped children count in its cutime)."""
    total = 0.0
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK")
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            children = [int(c) for c in f.read().split()]
    except OSError:
        return total
    return total + sum(tree_cpu(c) for c in children)


async def run_clients(base: str, lab: str, code: str, clients: int, per_client: int,
                      warmup: int = 2, rate: float = 0.0, server_pid: int | None = None) -> dict:
    """``rate`` > 0 paces each client to that many submissions a second (a student-like
    think time; a late answer sends the next one at once); 0 = back to back (saturation)."""
    import httpx
    async with httpx.AsyncClient(base_url=base, timeout=60) as http:
        tokens = []
        for i in range(clients):
            r = await http.post("/api/students", json={"name": f"bench-{i}"})
            tokens.append(r.json()["token"])
    host, port = base.removeprefix("http://").rsplit(":", 1)
    body = json.dumps({"code": code}).encode()
    latencies: list[float] = []
    server_times: list[float] = []
    failures: dict[int, int] = {}

    async def client(token: str) -> None:
        conn = Connection(host, int(port))
        # stagger the paced clients so they don't all fire on the same tick
        start = time.perf_counter() + (random.random() / rate if rate else 0.0)
        try:
            for k in range(warmup + per_client):
                if rate:
                    await asyncio.sleep(max(0.0, start + k / rate - time.perf_counter()))
                t0 = time.perf_counter()
                status, reply = await conn.post(f"/api/labs/{lab}/submissions", body, token)
                dt = time.perf_counter() - t0
                if status != 201 or reply["score"] != reply["max_score"]:
                    failures[status] = failures.get(status, 0) + 1
                    continue
                if k >= warmup:
                    latencies.append(dt)
                    server_times.append(reply["execution_time"])
        finally:
            conn.close()

    t0 = time.perf_counter()
    cpu0, server0 = time.process_time(), tree_cpu(server_pid) if server_pid else 0.0
    await asyncio.gather(*(client(t) for t in tokens))
    wall = time.perf_counter() - t0
    client_cpu = time.process_time() - cpu0
    server_cpu = tree_cpu(server_pid) - server0 if server_pid else float("nan")
    posts = len(latencies) + sum(failures.values()) + clients * warmup
    latencies.sort()
    server_times.sort()
    pct = lambda xs, q: 1e3 * xs[min(len(xs) - 1, int(q * (len(xs) - 1)))] if xs else float("nan")
    return {"n": len(latencies), "p50_ms": pct(latencies, 0.5), "p99_ms": pct(latencies, 0.99),
            "grading_p50_ms": pct(server_times, 0.5), "per_s": len(latencies) / wall,
            "failures": failures, "client_cpu_ms": 1e3 * client_cpu / max(1, posts),
            "server_cpu_ms": 1e3 * server_cpu / max(1, posts)}


def bench(runner: str, args, code: str, per_client: int) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"bench-grading-{runner}-") as data_dir:
        proc, base = start_server(runner, data_dir)
        try:
            return asyncio.run(run_clients(base, args.lab, code, args.clients, per_client,
                                           rate=args.rate, server_pid=proc.pid))
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--serve":
        serve(int(sys.argv[2]), sys.argv[3], sys.argv[4])
        return
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--per-client", type=int, default=40)
    p.add_argument("--baseline-per-client", type=int, default=8)
    p.add_argument("--lab", default="mean-vs-mode")
    p.add_argument("--runners", default="sandbox,fresh",
                   help="comma list of sandbox, fresh, inproc (inproc: diagnostic, no isolation)")
    p.add_argument("--rate", type=float, default=0.0,
                   help="submissions per second per client (0 = closed loop, back to back)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON too")
    args = p.parse_args()
    code = (ROOT / "labs" / args.lab / "reference.py").read_text()
    mode = f"each paced at {args.rate:g}/s" if args.rate else "closed loop, back to back"
    print(f"{os.cpu_count()} CPUs · lab {args.lab} · {args.clients} concurrent clients, "
          f"{mode}, POST → 201 latency", flush=True)
    rows = {}
    names = {"sandbox": "zygote sandbox", "fresh": "fresh python per submission",
             "inproc": "in-process (no isolation)"}
    for runner in args.runners.split(","):
        per = args.baseline_per_client if runner == "fresh" else args.per_client
        r = bench(runner, args, code, per)
        rows[runner] = r
        print(f"  {names[runner]:30s} n={r['n']:4d}  p50 {r['p50_ms']:7.1f} ms  p99 {r['p99_ms']:7.1f} ms  "
              f"{r['per_s']:6.1f} /s  (grading itself p50 {r['grading_p50_ms']:.1f} ms)"
              + (f"  failures {r['failures']}" if r["failures"] else ""), flush=True)
        print(f"  {'':30s} CPU per POST: server {r['server_cpu_ms']:.1f} ms (with its zygote and "
              f"children), client {r['client_cpu_ms']:.1f} ms", flush=True)
    if "sandbox" in rows and "fresh" in rows:
        ratio = rows["fresh"]["p50_ms"] / rows["sandbox"]["p50_ms"]
        tput = rows["sandbox"]["per_s"] / rows["fresh"]["per_s"]
        s = rows["sandbox"]
        rows["ratio_p50"], rows["ratio_throughput"] = ratio, tput
        print(f"  ratio: p50 {ratio:.1f}× lower, throughput {tput:.1f}× higher with the zygote")
        print(f"  SPEC §10: p50 ≤ 30 ms {'OK' if s['p50_ms'] <= 30 else 'MISSED'} · "
              f"p99 ≤ 150 ms {'OK' if s['p99_ms'] <= 150 else 'MISSED'} · "
              f"≥ 3× {'OK' if ratio >= 3 else 'MISSED'}")
    print(f"  (load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
