"""Benchmark helper (not a test): the CPU of one graded submission at saturation, every
process counted. Used by ``bench_grading_phases.py --saturation``.

The real server as served (uvicorn, the grading process, its zygote, a fresh sandboxed child
per submission), ``bench_grading``'s 16 clients back to back, and the CPU each process and
each of its threads spent over the measured run, from /proc (user and system apart), divided
by the submissions graded in it:

* the web process, thread by thread (the event loop: HTTP, routing, the body, the response;
  the worker threads: the token lookup; the grading threads: admission, the hand-off to the
  grading process, the result's validation and encoding; the host reader; the result writer:
  the SQLite insert and commit);
* the grading process, thread by thread (the grading threads: the lab's hidden tests, the
  requests to the child and its replies decoded; the warm-child thread: fork requests, the
  hello, the /proc vetting; the zygote reader: fork and exit notices);
* the zygote itself (fork, reap) and its children (every sandboxed child, reaped: its
  ``cutime``/``cstime``, with their minor page faults);
* the load generator, apart.

Threads are named from ``py-spy dump`` (their native ids); threads that ended during the run
are in "(ended threads)". With ``spy=True`` py-spy also samples the two Python processes
during the run and splits each thread's CPU over the functions it was in (blocking waits
left out), for where a thread's share goes; those splits are samples, and rough ones: a
thread waiting for the GIL after a system call (or for a lock) is seen at that line as if it
ran, so under contention lines that release the GIL (pipe writes, ``os.urandom``, commits)
are over-counted. The table itself (from /proc) is exact.
"""
from __future__ import annotations

import asyncio
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TICK = os.sysconf("SC_CLK_TCK")
#: leaf frames where a sampled thread is blocked, not computing
BLOCKING = ("Condition.wait", "_read_exactly", "recv_fds", "Runner.run", "Queue.get",
            "Event.wait", "FrameReader._fill (server/grader/frames.py:129)", "select (",
            "SimpleQueue.get", "_worker (", "sleep (")


def _stat(path: str) -> list[str]:
    with open(path) as f:
        return f.read().rsplit(")", 1)[1].split()


def process_cpu(pid: int) -> dict:
    """user/system seconds of ``pid`` itself and of its reaped children, its children's minor
    faults, and per thread (native id → (user, system))."""
    s = _stat(f"/proc/{pid}/stat")
    threads = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            t = _stat(f"/proc/{pid}/task/{tid}/stat")
        except OSError:
            continue
        threads[int(tid)] = (int(t[11]) / TICK, int(t[12]) / TICK)
    return {"user": int(s[11]) / TICK, "sys": int(s[12]) / TICK, "cuser": int(s[13]) / TICK,
            "csys": int(s[14]) / TICK, "minflt": int(s[7]), "cminflt": int(s[8]), "threads": threads}


def children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def _py_spy() -> str | None:
    """py-spy on the PATH, or beside this interpreter (a venv not activated)."""
    beside = Path(sys.executable).with_name("py-spy")
    return shutil.which("py-spy") or (str(beside) if beside.exists() else None)


def thread_names(pid: int) -> dict[int, str]:
    """Native thread id → Python thread name (py-spy dump), digits at the end dropped."""
    spy = _py_spy()
    if spy is None:
        return {}
    out = subprocess.run([spy, "dump", "--nonblocking", "-p", str(pid)],
                         capture_output=True, text=True, timeout=30).stdout
    return {int(tid): re.sub(r"[-_ ]?\d+$", "", name) or name
            for tid, name in re.findall(r'^Thread (\d+) \([a-z]+\): "([^"]*)"', out, re.M)}


def _delta(before: dict, after: dict, names: dict[int, str]) -> dict:
    rows: Counter = Counter()
    for tid, (u, s) in after["threads"].items():
        u0, s0 = before["threads"].get(tid, (0.0, 0.0))
        name = names.get(tid, "(unnamed)")
        rows[(name, "user")] += u - u0
        rows[(name, "sys")] += s - s0
    for kind in ("user", "sys"):
        ended = after[kind] - before[kind] - sum(v for (n, k), v in rows.items() if k == kind)
        rows[("(ended threads)", kind)] += max(0.0, ended)
    return {"threads": rows, "user": after["user"] - before["user"],
            "sys": after["sys"] - before["sys"], "cuser": after["cuser"] - before["cuser"],
            "csys": after["csys"] - before["csys"], "cminflt": after["cminflt"] - before["cminflt"],
            "minflt": after["minflt"] - before["minflt"]}


def _spy_split(raw: str, names: dict[int, str]) -> dict[str, Counter]:
    """thread name → Counter(function → samples), blocking leaves left out."""
    out: dict[str, Counter] = {}
    for line in Path(raw).read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        frames = stack.split(";")
        m = re.match(r"thread \((\d+)\)", frames[0])
        if not m or any(b in frames[-1] for b in BLOCKING):
            continue
        name = names.get(int(m.group(1)), frames[0])
        out.setdefault(name, Counter())[_phase(frames)] += int(n)
    return out


#: (phase, frame text): the first whose text appears in a sample's stack (innermost first)
PHASES = [
    ("SQLite commit", "Connection.commit ("), ("SQLite insert", "ResultWriter._commit"),
    ("token lookup", "student_for_token"), ("result JSON → pydantic", "model_validate_json"),
    ("result pydantic → JSON", "model_dump_json"), ("result row json.loads", "loads (json/"),
    ("msgpack hand-off", "childproc.py"), ("admission", "LabService.admit"),
    ("uuid/seed", "uuid4"), ("body → SubmissionIn", "request_body_to_args"),
    ("dependencies", "solve_dependencies"), ("HTTP send", "RequestResponseCycle.send"),
    ("vet (/proc)", "_vet_child"), ("hello", "_ready_child"), ("fork request", "fork ("),
    ("reply decode", "Session._read"), ("reply decode", "Session._value"),
    ("request encode", "Session._request"), ("child write", "write_frame"),
    ("close child", "Session.close"), ("LabResult", "_result ("), ("hidden tests", "tests.py"),
    ("driver", "driver.py"), ("routing/middleware", "starlette"), ("uvicorn", "uvicorn"),
]


def _phase(frames: list[str]) -> str:
    for frame in reversed(frames):
        for phase, text in PHASES:
            if text in frame:
                return phase
    return frames[-1][:60]


def measure(lab_id: str, clients: int, per_client: int, spy: bool = False) -> dict:
    sys.path.insert(0, str(ROOT / "tests" / "bench"))
    from bench_grading import run_clients, start_server
    code = (ROOT / "labs" / lab_id / "reference.py").read_text()
    with tempfile.TemporaryDirectory() as d:
        proc, base = start_server("sandbox", d)
        try:
            asyncio.run(run_clients(base, lab_id, code, clients, 3, warmup=0))
            web = proc.pid
            grading = children(web)[0]
            zygote = children(grading)[0]
            names = {**thread_names(web), **thread_names(grading)}
            spies = []
            if spy:
                spies = [subprocess.Popen(
                    [_py_spy() or "py-spy", "record", "--nonblocking", "-r", "200", "-f", "raw", "-t", "-o",
                     f"{d}/{pid}.raw", "-p", str(pid)], stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL) for pid in (web, grading)]
                time.sleep(1.0)
            load0 = os.getloadavg()[0]
            before = {k: process_cpu(p) for k, p in (("web", web), ("grading", grading),
                                                     ("zygote", zygote))}
            cpu0 = time.process_time()
            r = asyncio.run(run_clients(base, lab_id, code, clients, per_client, warmup=0))
            client = time.process_time() - cpu0
            time.sleep(0.3)     # the last children reaped
            after = {k: process_cpu(p) for k, p in (("web", web), ("grading", grading),
                                                    ("zygote", zygote))}
            names.update({**thread_names(web), **thread_names(grading)})
            split = {}
            for s in spies:
                s.send_signal(2)
                s.wait(30)
            for pid in (web, grading) if spy else ():
                if os.path.exists(f"{d}/{pid}.raw"):
                    split[pid] = _spy_split(f"{d}/{pid}.raw", names)
        finally:
            proc.terminate()
            proc.wait(10)
    graded = r["n"]
    return {"graded": graded, "per_s": r["per_s"], "p50_ms": r["p50_ms"], "p99_ms": r["p99_ms"],
            "failures": r["failures"], "client": client, "load": (load0, os.getloadavg()[0]),
            "web": _delta(before["web"], after["web"], names),
            "grading": _delta(before["grading"], after["grading"], names),
            "zygote": _delta(before["zygote"], after["zygote"], {}),
            "split": {"web": split.get(web, {}), "grading": split.get(grading, {})}}


def report(m: dict) -> None:
    n = max(1, m["graded"])
    ms = lambda s: 1e3 * s / n  # noqa: E731
    print(f"{m['graded']} graded at saturation · {m['per_s']:.1f} graded/s · p50 "
          f"{m['p50_ms']:.0f} ms p99 {m['p99_ms']:.0f} ms · load average {m['load'][0]:.1f} → "
          f"{m['load'][1]:.1f} on {os.cpu_count()} CPUs"
          + (f" · failures {m['failures']}" if m["failures"] else ""))
    print(f"\n  {'CPU ms per graded submission':46s} {'user':>6s} {'sys':>6s} {'total':>6s}")
    total = 0.0
    for proc in ("web", "grading"):
        d = m[proc]
        rows = d["threads"]
        title = "web process (uvicorn)" if proc == "web" else "grading process"
        print(f"  {title:46s} {ms(d['user']):6.2f} {ms(d['sys']):6.2f} "
              f"{ms(d['user'] + d['sys']):6.2f}")
        total += d["user"] + d["sys"]
        for name in sorted({k for k, _ in rows}, key=lambda k: -(rows[(k, 'user')] + rows[(k, 'sys')])):
            u, s = rows[(name, "user")], rows[(name, "sys")]
            if u + s <= 0:
                continue
            print(f"    {name:44s} {ms(u):6.2f} {ms(s):6.2f} {ms(u + s):6.2f}")
            split = m["split"][proc].get(name)
            if split:
                whole = sum(split.values())
                for phase, k in split.most_common(8):
                    if k / whole >= 0.04:
                        print(f"      {'≈ ' + phase:42s} {'':13s} {ms((u + s) * k / whole):6.2f}")
    z = m["zygote"]
    print(f"  {'zygote (fork, reap)':46s} {ms(z['user']):6.2f} {ms(z['sys']):6.2f} "
          f"{ms(z['user'] + z['sys']):6.2f}")
    print(f"  {'sandboxed children (reaped)':46s} {ms(z['cuser']):6.2f} {ms(z['csys']):6.2f} "
          f"{ms(z['cuser'] + z['csys']):6.2f}")
    print(f"    {'their minor page faults (per child)':44s} {z['cminflt'] / n:20.0f}")
    print(f"    {'the zygote own (copy-on-write), per fork':44s} {z['minflt'] / n:20.0f}")
    total += z["user"] + z["sys"] + z["cuser"] + z["csys"]
    print(f"  {'server, every process':46s} {'':13s} {ms(total):6.2f}")
    print(f"  {'load generator (apart)':46s} {'':13s} {ms(m['client']):6.2f}")
