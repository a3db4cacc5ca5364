"""Benchmark (not a test): where the CPU of one graded submission goes, phase by phase.

    .venv/bin/python tests/bench/bench_grading_phases.py [--runs 60] [--lab mean-vs-mode]

CPU time, not wall time, is what decides throughput on two shared cores, so every row is CPU
milliseconds per submission, in the process that spends it:

* the sandbox (one submission at a time, the real grader with no warm children, so fork and
  confinement are on the path; the lab's real hidden tests): the trusted parent's grading
  thread per phase (``thread_time``), the child per phase (its own ``process_time`` at the
  hello, after loading and after its last answer; the rest, to its exit, from the zygote's
  rusage, with its page faults), the zygote (fork and reap, from /proc);
* the HTTP path: the real server (uvicorn, as served) with the in-process runner, and the CPU
  of each of its threads per POST: the event loop (HTTP, routing, JSON), the worker threads
  that run the token lookup, the grading threads (admission, queue, the driver without a
  sandbox) and the result writer (the SQLite commit);
* the admission and fair queue alone (LabService, a job that does nothing);
* ``--compare [--rate 2]``: ``bench_grading``'s 16 clients (paced, or back to back with
  ``--rate 0``) against the old in-process grading, the grading process at nice 0 and as served
  (nice 5), one after the other in the same run: the pipe hop and the priority, apart;
* ``--web-cpu``: the real server as served (the real sandboxed grader), each lab's reference
  POSTed one at a time, and the CPU per submission of the web (uvicorn) process itself beside
  that of every process below it (the grading process, its zygote and the children): what the
  trusted grading work leaves on the web process's one core; beside it, in the same run, the
  old way (the web process owning the grader and running the hidden tests itself);
* ``--saturation [--spy]``: the real server as served, ``bench_grading``'s 16 clients back to
  back, and the CPU of one graded submission in every process and thread, user and system
  apart (``bench_grading_saturation``); ``--spy`` splits each thread's share by function
  (py-spy samples).

The machine is shared: the figures are medians (sandbox) or means (HTTP) over --runs; the
load average is printed beside them.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "bench"))
TICK = os.sysconf("SC_CLK_TCK")


def med(xs) -> float:
    return 1e3 * statistics.median(xs) if xs else float("nan")


def proc_cpu(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def profile_sandbox(lab, code: str, runs: int) -> dict:
    from server.grader import Grader, sandbox
    from server.labs import driver

    grader = Grader(warm_children=0)
    grader.start()
    if not grader.status()["available"]:
        sys.exit(f"grader unavailable: {grader.status()['reason']}")
    rows: dict[str, list[float]] = {}
    mark: dict = {}

    def add(name: str, value: float) -> None:
        rows.setdefault(name, []).append(value)

    orig_fork, orig_vet, orig_ready = grader._zygote_fork, grader._vet_child, grader._ready_child

    def fork():
        t = time.thread_time()
        forked = orig_fork()
        mark["fork"] = time.thread_time() - t
        mark["forked"] = time.thread_time()
        return forked

    def vet(pid, layers, errors):
        mark["hello"] = time.thread_time() - mark["forked"]
        t = time.thread_time()
        orig_vet(pid, layers, errors)
        mark["vet"] = time.thread_time() - t

    def ready(deadline, vet=True):
        forked, hello = orig_ready(deadline, vet=vet)
        mark["child_hello_cpu"] = hello.get("cpu", 0.0)
        mark["exit"] = forked.exit
        return forked, hello

    grader._zygote_fork, grader._vet_child, grader._ready_child = fork, vet, ready
    orig_reply = sandbox.Session._reply

    def reply(self, what, cap):
        r = orig_reply(self, what, cap)
        mark.setdefault("replies", []).append(r.get("cpu", 0.0))
        return r

    sandbox.Session._reply = reply  # type: ignore[method-assign]

    class Runner:
        limits = grader.limits

        def session(self, source):
            class Timed:
                def __enter__(self_inner):
                    t = time.thread_time()
                    self_inner.s = grader.session(source)
                    child = self_inner.s.__enter__()
                    mark["enter"] = time.thread_time() - t
                    mark["tests0"] = time.thread_time()
                    return child

                def __exit__(self_inner, *exc):
                    mark["tests"] = time.thread_time() - mark["tests0"]
                    mark["decode"] = self_inner.s.decode_seconds
                    t = time.thread_time()
                    self_inner.s.__exit__(*exc)
                    mark["close"] = time.thread_time() - t
            return Timed()

    zpid = grader.zygote_info["pid"]
    runner = Runner()
    z0 = 0.0
    for i in range(runs + 5):
        if i == 5:
            z0, p0 = proc_cpu(zpid), time.process_time()
        mark.clear()
        t = time.thread_time()
        result = driver.grade(lab, code, runner, seed=i)
        total = time.thread_time() - t
        assert result.score == result.max_score, result
        slot = mark["exit"]
        slot.event.wait(2)
        if i < 5:
            continue
        replies = mark.get("replies", [0.0])
        add("parent: zygote fork request", mark["fork"])
        add("parent: waiting for the hello", mark["hello"])
        add("parent: vet the child (/proc)", mark["vet"])
        add("parent: send code, read load reply", mark["enter"] - mark["fork"] - mark["hello"] - mark["vet"])
        add("parent: hidden tests (checks + calls)", mark["tests"] - mark["decode"])
        add("parent: reply decoding", mark["decode"])
        add("parent: close (kill, fds, CPU read)", mark["close"])
        add("parent: result (LabResult, feedback)", total - mark["enter"] - mark["tests"] - mark["close"])
        add("child: fork return + confinement", mark["child_hello_cpu"])
        add("child: load code", replies[0] - mark["child_hello_cpu"])
        add("child: calls", replies[-1] - replies[0])
        add("child: exit (after its last answer)", (slot.cpu or 0.0) - replies[-1])
        rows.setdefault("child faults", []).append((slot.faults or 0) / 1e3)
        rows.setdefault("child total", []).append(slot.cpu or 0.0)
    time.sleep(0.3)
    zygote = (proc_cpu(zpid) - z0) / runs
    parent_process = (time.process_time() - p0) / runs
    grader.stop()
    return {"rows": rows, "zygote": zygote, "parent_process": parent_process}


def profile_http(lab, code: str, runs: int) -> dict:
    """POSTs against the real server with the in-process runner; CPU per thread per POST."""
    import httpx

    from bench_grading import start_server

    def threads(pid: int, names: dict) -> Counter:
        out: Counter = Counter()
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            name = names.get(tid, "other")
            name = name.rstrip("0123456789").rstrip("-_ ") or name
            out[name] += (int(fields[11]) + int(fields[12])) / TICK
        return out

    with tempfile.TemporaryDirectory() as d:
        proc, base = start_server("inproc", d)
        try:
            with httpx.Client(base_url=base, timeout=30) as c:
                token = c.post("/api/students", json={"name": "b"}).json()["token"]
                h = {"Authorization": f"Bearer {token}"}
                for _ in range(5):
                    assert c.post(f"/api/labs/{lab.id}/submissions", json={"code": code},
                                  headers=h).status_code == 201
                os.kill(proc.pid, signal.SIGUSR1)
                time.sleep(0.5)
                names = {str(k): v for k, v in json.loads((Path(d) / "threads.json").read_text()).items()}
                before = threads(proc.pid, names)
                for _ in range(runs):
                    r = c.post(f"/api/labs/{lab.id}/submissions", json={"code": code}, headers=h)
                    assert r.status_code == 201, r.text
                time.sleep(0.3)
                after = threads(proc.pid, names)
        finally:
            proc.terminate()
            proc.wait(10)
    return {k: (after[k] - before[k]) / runs for k in after}


def profile_admission(runs: int) -> float:
    from server.labs.service import LabService

    service = LabService(1_000_000, per_address=10_000, student_seconds=1e9, address_seconds=1e9)
    t = time.process_time()
    for i in range(runs):
        admission = service.admit(f"s{i % 50}")
        service.submit(admission, int).result()
        admission.release()
    cpu = (time.process_time() - t) / runs
    service.shutdown()
    return cpu


#: the ways of grading the comparisons serve: the old in-process one, and the grading process
#: without and with its lower priority (as served)
VARIANTS = {"web": "hidden tests in the web process", "process0": "grading process, nice 0",
            "process": "grading process, nice 5 (as served)"}


def serve_variant(port: int, data_dir: str, variant: str) -> None:
    """The server as ``bench_grading`` serves it (budgets lifted), grading one of VARIANTS'
    ways: ``web`` is the old one, the sandboxed grader owned by the web process and the
    hidden tests on its grading threads."""
    from contextlib import asynccontextmanager

    import uvicorn

    from server.app import create_app
    from server.grader import Grader
    from server.labs.host import GradingHost
    from server.labs.service import WORKERS, LabService
    from server.settings import Settings

    settings = Settings(data_dir=Path(data_dir), train_on_startup=False, viser=False,
                        start_grader=(variant == "process"), rate_limit_per_minute=1_000_000,
                        instructor_token="bench-instructor")
    app = create_app(settings)
    app.state.lab_service = LabService(1_000_000, per_address=10_000, student_seconds=1e9,
                                       address_seconds=1e9)
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a):
        async with inner(a) as state:
            if variant != "process":
                a.state.grader = Grader() if variant == "web" else GradingHost(workers=WORKERS,
                                                                                nice=0)
                a.state.grader.start()
            yield state
            if variant != "process":
                a.state.grader.stop()

    app.router.lifespan_context = lifespan
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)


def start_variant(data_dir: str, variant: str):
    import subprocess

    from bench_grading import free_port, wait_until_grading
    port = free_port()
    proc = subprocess.Popen([sys.executable, __file__, "--serve-variant", str(port), data_dir,
                             variant], cwd=ROOT)
    return proc, wait_until_grading(proc, f"http://127.0.0.1:{port}")


def compare_http(lab_id: str, clients: int, per_client: int, rate: float) -> dict:
    """bench_grading's clients (paced at ``rate`` a second each, or back to back) against
    each of VARIANTS in turn, in this one run."""
    import asyncio

    from bench_grading import run_clients
    code = (ROOT / "labs" / lab_id / "reference.py").read_text()
    out = {}
    for variant in VARIANTS:
        with tempfile.TemporaryDirectory() as d:
            proc, base = start_variant(d, variant)
            try:
                out[variant] = asyncio.run(run_clients(base, lab_id, code, clients, per_client,
                                                       rate=rate, server_pid=proc.pid))
            finally:
                proc.terminate()
                proc.wait(10)
    return out


def profile_web_cpu(lab_ids: list[str], runs: int, where: str) -> dict[str, tuple[float, float]]:
    """Per lab: CPU seconds per graded POST of the web process alone, and of everything
    below it (the real server, the real sandbox, one submission at a time). ``where``:
    ``process`` (as served: the grading process) or ``web`` (the old in-process grading)."""
    import httpx

    from bench_grading import start_server, tree_cpu

    out = {}
    with tempfile.TemporaryDirectory() as d:
        proc, base = start_server("sandbox", d) if where == "process" else start_variant(d, "web")
        try:
            with httpx.Client(base_url=base, timeout=30) as c:
                token = c.post("/api/students", json={"name": "b"}).json()["token"]
                h = {"Authorization": f"Bearer {token}"}
                for lab_id in lab_ids:
                    code = (ROOT / "labs" / lab_id / "reference.py").read_text()
                    url = f"/api/labs/{lab_id}/submissions"
                    for _ in range(3):
                        assert c.post(url, json={"code": code}, headers=h).status_code == 201
                    time.sleep(0.3)
                    web0, all0 = proc_cpu(proc.pid), tree_cpu(proc.pid)
                    for _ in range(runs):
                        r = c.post(url, json={"code": code}, headers=h)
                        assert r.status_code == 201 and r.json()["score"] == r.json()["max_score"], r.text
                    time.sleep(0.3)
                    web = (proc_cpu(proc.pid) - web0) / runs
                    out[lab_id] = (web, (tree_cpu(proc.pid) - all0) / runs - web)
        finally:
            proc.terminate()
            proc.wait(10)
    return out


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--serve-variant":
        serve_variant(int(sys.argv[2]), sys.argv[3], sys.argv[4])
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--lab", default="mean-vs-mode")
    ap.add_argument("--web-cpu", action="store_true",
                    help="only the web process's CPU per graded submission, for every lab")
    ap.add_argument("--compare", action="store_true",
                    help="bench_grading's 16 clients against each way of grading, same run")
    ap.add_argument("--rate", type=float, default=2.0,
                    help="with --compare: submissions a second per client (0 = back to back)")
    ap.add_argument("--per-client", type=int, default=20)
    ap.add_argument("--saturation", action="store_true",
                    help="16 clients back to back, CPU per graded submission in every process")
    ap.add_argument("--spy", action="store_true", help="with --saturation: py-spy splits")
    args = ap.parse_args()
    if args.saturation:
        import bench_grading_saturation as sat
        sat.report(sat.measure(args.lab, 16, args.per_client, spy=args.spy))
        return
    if args.compare:
        load0 = os.getloadavg()[0]
        rows = compare_http(args.lab, 16, args.per_client, args.rate)
        mode = f"each paced at {args.rate:g}/s" if args.rate else "back to back"
        print(f"lab {args.lab} · 16 clients {mode} · load average {load0:.1f} → "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        for variant, r in rows.items():
            print(f"  {VARIANTS[variant]:38s} n={r['n']:4d}  p50 {r['p50_ms']:6.1f} ms  p99 "
                  f"{r['p99_ms']:6.1f} ms  {r['per_s']:6.1f} /s  server CPU {r['server_cpu_ms']:.1f}"
                  f" ms a POST" + (f"  failures {r['failures']}" if r["failures"] else ""))
        return
    if args.web_cpu:
        from server.labs.registry import LAB_IDS
        load0 = os.getloadavg()[0]
        figures = {where: profile_web_cpu(list(LAB_IDS), args.runs, where)
                   for where in ("web", "process")}
        print(f"{args.runs} submissions per lab, one at a time, real server and sandbox · load "
              f"average {load0:.1f} → {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        print(f"  CPU ms per submission  {'hidden tests in the web process':>34s}"
              f"  {'in the grading process (as served)':>36s}")
        print(f"  {'lab':20s} {'web process':>17s} {'below it':>16s} {'web process':>19s} "
              f"{'below it':>16s}")
        for lab_id in LAB_IDS:
            (w0, b0), (w1, b1) = figures["web"][lab_id], figures["process"][lab_id]
            print(f"  {lab_id:20s} {1e3 * w0:17.1f} {1e3 * b0:16.1f} {1e3 * w1:19.1f} "
                  f"{1e3 * b1:16.1f}")
        return
    from server.labs.registry import Registry
    reg = Registry()
    reg.load_all()
    lab = reg.get(args.lab)
    code = (ROOT / "labs" / args.lab / "reference.py").read_text()
    load0 = os.getloadavg()[0]
    sb = profile_sandbox(lab, code, args.runs)
    http = profile_http(lab, code, args.runs)
    admission = profile_admission(max(200, args.runs))
    print(f"lab {args.lab} · {args.runs} submissions one at a time · load average "
          f"{load0:.1f} → {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (a shared machine)")
    print(f"\n  {'CPU per submission':44s} {'ms':>7s}")
    child = sb["rows"]
    for name, values in child.items():
        if name == "child faults":
            print(f"  {'child: minor page faults (thousands)':44s} {med(values) / 1e3:7.3f}")
        elif name == "child total":
            print(f"  {'child: total (rusage, to its exit)':44s} {med(values):7.2f}")
        else:
            print(f"  {name:44s} {med(values):7.2f}")
    print(f"  {'zygote: fork + reap (mean)':44s} {1e3 * sb['zygote']:7.2f}")
    print(f"  {'grading process, all threads (mean)':44s} {1e3 * sb['parent_process']:7.2f}")
    print("  HTTP path (in-process runner), per POST:")
    for name, cpu in sorted(http.items(), key=lambda kv: -kv[1]):
        if cpu > 0.00005:
            print(f"    {name:42s} {1e3 * cpu:7.2f}")
    print(f"    {'all threads':42s} {1e3 * sum(http.values()):7.2f}")
    print(f"  {'admission + fair queue (LabService alone)':44s} {1e3 * admission:7.2f}")


if __name__ == "__main__":
    main()
