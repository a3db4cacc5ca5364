"""Benchmark (not a test): several processes on one PostgreSQL database, SPEC §11.

    .venv/bin/python tests/bench/bench_multi.py [--clients 16] [--seconds 20]
                                                [--students 300] [--window 60]
                                                [--skip-grading] [--skip-class]

PostgreSQL: LECTURE_TEST_PG_URL's server (``.ci/pg-cluster`` starts one); a fresh database per
part. Printed:

1. Grading over HTTP, ``mean-vs-mode`` reference solution, ``--clients`` closed-loop clients
   (each POSTs again when its answer arrives) for ``--seconds``: throughput and p50 / p99 from
   POST to response, for ``--grading local`` (one app process grading in its own zygote) and
   ``--grading queue`` with 1 and with 2 ``lecture grade-worker`` processes (2 grading threads
   each) (4 grading threads each, as the local
   service has) behind one app process. Same database, same code, same run: the local row is the
   baseline. The per-student limits are lifted (each client submits far more often than a
   student may); the per-student queue slot still applies.
2. The class of SPEC §10 (bench_class.py's students: join, every chapter, every quiz, every
   lab): first as bench_class.py runs it (one process, SQLite: the baseline), then through HAProxy (docs/deploy.md's configuration, TLS) with two app processes,
   ``--grading queue`` and one grade worker.

The machine is shared (2 cores, other work running): compare rows of the same run only.
"""
from __future__ import annotations

import argparse
import asyncio
import importlib.util
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.multi.cluster import Cluster, free_port  # noqa: E402

#: the app process of part 1: the served app with the per-student limits lifted
LAUNCH = r"""
import sys
from contextlib import asynccontextmanager
from pathlib import Path
import uvicorn
import server.queue.backend as backend
from server.app import create_app
from server.settings import Settings
backend.STUDENT_SECONDS_PER_MINUTE = 1e9
port, data, url, grading = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
settings = Settings(data_dir=Path(data), train_on_startup=False, viser=False, database_url=url,
                    grading=grading, start_grader=(grading == "local"),
                    rate_limit_per_minute=1_000_000, instructor_token="bench-instructor")
app = create_app(settings)
inner = app.router.lifespan_context

@asynccontextmanager
async def lifespan(a):
    async with inner(a) as state:
        service = a.state.lab_service            # the shared one (its bucket in the database)
        service.per_address, service.student_seconds, service.address_seconds = 10_000, 1e9, 1e9
        service.max_waiting = 10_000
        yield state

app.router.lifespan_context = lifespan
uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)
"""


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def new_database() -> str:
    from tests.multi.pg import new_database as make
    return make("bench")


async def closed_loop(base: str, clients: int, seconds: float, code: str):
    async with httpx.AsyncClient(base_url=base, timeout=120) as c:
        tokens = []
        for i in range(clients):
            r = await c.post("/api/students", json={"name": f"Client {i}"})
            tokens.append(r.json()["token"])
    latencies: list[float] = []
    grading: list[float] = []
    errors: list[str] = []
    stop_at = time.perf_counter() + seconds

    async def client(token: str) -> None:
        async with httpx.AsyncClient(base_url=base, timeout=120,
                                     headers={"Authorization": f"Bearer {token}"}) as c:
            while time.perf_counter() < stop_at:
                t0 = time.perf_counter()
                r = await c.post("/api/labs/mean-vs-mode/submissions", json={"code": code})
                if r.status_code == 201:
                    latencies.append((time.perf_counter() - t0) * 1000)
                    grading.append(r.json()["execution_time"] * 1000)
                else:
                    errors.append(f"{r.status_code}: {r.text[:120]}")
                    await asyncio.sleep(0.05)

    t0 = time.perf_counter()
    await asyncio.gather(*(client(t) for t in tokens))
    return latencies, grading, errors, time.perf_counter() - t0


def wait_http(url: str, proc: subprocess.Popen, log: Path, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the app exited:\n{log.read_text()[-3000:]}")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise SystemExit(f"{url} did not answer")


def grading_part(args) -> None:
    from tests.labs.conftest import source
    code = source("mean-vs-mode", "reference.py")
    print(f"\n1. Grading over HTTP: {args.clients} closed-loop clients for {args.seconds:g} s "
          f"(mean-vs-mode reference)")
    print(f"  {'mode':24s} {'graded':>7s} {'per s':>7s} {'p50 ms':>8s} {'p99 ms':>8s} "
          f"{'grade p50':>10s} {'errors':>7s}")
    for mode, workers in (("local", 0), ("queue", 1), ("queue", 2)):
        with tempfile.TemporaryDirectory() as tmp:
            url, port = new_database(), free_port()
            log = Path(tmp) / "app.log"
            procs = [subprocess.Popen([sys.executable, "-c", LAUNCH, str(port), tmp, url, mode],
                                      cwd=ROOT, stdout=open(log, "wb"), stderr=subprocess.STDOUT)]
            try:
                wait_http(f"http://127.0.0.1:{port}/healthz", procs[0], log)
                for w in range(workers):
                    procs.append(subprocess.Popen(
                        [sys.executable, "-m", "server.cli", "grade-worker", "--database-url", url,
                         "--jobs", "4", "--name", f"bench-{w}"], cwd=ROOT,
                        stdout=open(Path(tmp) / f"w{w}.log", "wb"), stderr=subprocess.STDOUT))
                if workers:
                    _wait_workers(url, workers)
                base = f"http://127.0.0.1:{port}"
                asyncio.run(closed_loop(base, 2, 2.0, code))        # warm up
                lat, grade, errors, took = asyncio.run(
                    closed_loop(base, args.clients, args.seconds, code))
                label = "local" if not workers else f"queue, {workers} worker(s)"
                if lat:
                    print(f"  {label:24s} {len(lat):7d} {len(lat) / took:7.1f} "
                          f"{statistics.median(lat):8.1f} {pct(lat, 0.99):8.1f} "
                          f"{statistics.median(grade):10.1f} {len(errors):7d}")
                else:
                    print(f"  {label:24s} nothing graded; errors: {errors[:2]}")
                for e in errors[:2]:
                    print(f"    {e}")
            finally:
                for p in procs:
                    p.terminate()
                for p in procs:
                    try:
                        p.wait(20)
                    except subprocess.TimeoutExpired:
                        p.kill()


def _wait_workers(url: str, n: int, timeout: float = 60) -> None:
    from sqlalchemy import create_engine, text
    engine = create_engine(url)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with engine.connect() as conn:
            if conn.execute(text("SELECT count(*) FROM server_nodes WHERE kind = 'worker'")).scalar() >= n:
                engine.dispose()
                return
        time.sleep(0.3)
    raise SystemExit("the grade workers did not come up")


def class_baseline(args) -> None:
    """bench_class.py as it is: one process, SQLite, local grading — the same run's baseline."""
    print("\n2a. Baseline, same run: bench_class.py, one process on SQLite, local grading")
    cmd = [sys.executable, str(ROOT / "tests/bench/bench_class.py"), "--students",
           str(args.students), "--window", str(args.window)]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True).stdout
    print("\n".join("   " + line for line in out.splitlines()))


def class_part(args) -> None:
    spec = importlib.util.spec_from_file_location("bench_class", ROOT / "tests/bench/bench_class.py")
    bench_class = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_class)
    from sims.cache import ModelCache
    models = ModelCache(Path(os.environ.get("LECTURE_TEST_MODELS", ROOT / ".cache" / "test-models")))
    with tempfile.TemporaryDirectory() as tmp:
        c = Cluster(root=Path(tmp), database_url=new_database(), models_dir=models.root,
                    class_mode=args.class_mode, viser=False, token=bench_class.TOKEN)
        try:
            c.start_app("app1")
            c.wait_app("app1")
            c.start_app("app2")
            c.start_worker(jobs=4)
            c.wait_app("app2")
            c.wait_worker()
            c.start_balancer()
            c.wait_balanced()
            # httpx trusts the balancer's throwaway certificate (issued for 127.0.0.1)
            os.environ["SSL_CERT_FILE"] = str(Path(tmp) / "crt.pem")
            print(f"\n2b. The class through HAProxy (TLS), two app processes, --grading queue, "
                  f"one grade worker (cpu count {os.cpu_count()}; the machine is shared)")
            ns = argparse.Namespace(students=args.students, window=args.window, grace=120.0,
                                    class_mode=args.class_mode, labs=",".join(bench_class.LABS))
            asyncio.run(bench_class.run(ns, c.url))
        finally:
            c.stop()
            for name in ("app1", "app2", "worker"):
                text = (Path(tmp) / f"{name}.log").read_text(errors="replace") \
                    if (Path(tmp) / f"{name}.log").exists() else ""
                if "Traceback" in text:
                    print(f"\n{name}: a traceback in its log:\n" + text.split("Traceback")[1][-1500:])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--students", type=int, default=300)
    p.add_argument("--window", type=float, default=60.0)
    p.add_argument("--class-mode", action="store_true")
    p.add_argument("--skip-grading", action="store_true")
    p.add_argument("--skip-class", action="store_true")
    p.add_argument("--skip-baseline", action="store_true",
                   help="no one-process SQLite run of the class before the balanced one")
    args = p.parse_args()
    if not os.environ.get("LECTURE_TEST_PG_URL"):
        print("set LECTURE_TEST_PG_URL (eval \"$(.ci/pg-cluster start DIR)\" starts a server)")
        return 2
    if not shutil.which("haproxy") and not Path("/usr/sbin/haproxy").exists() and not args.skip_class:
        print("haproxy is needed for the class part (apt-get install haproxy), or --skip-class")
        return 2
    print(f"cpu count {os.cpu_count()}; load average {os.getloadavg()[0]:.1f} "
          f"(the machine is shared: compare rows of this run only)")
    if not args.skip_grading:
        grading_part(args)
    if not args.skip_class:
        if not args.skip_baseline:
            class_baseline(args)
        class_part(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
