"""Benchmark (not a test): the 2-D frame gaps of N sim sessions, without and with 20 of them
also watched in 3-D through Viser (SPEC §9, §10), beside a bare WebSocket baseline.

    .venv/bin/python tests/bench/bench_viser.py [--sessions 200] [--watchers 20] [--seconds 10]
                                                [--sim road] [--watch-sim bench] [--rounds 1]

Starts the real app (uvicorn, loopback, temp data dir, the test model cache, Viser on, served
as ``lecture serve`` serves) in a subprocess. With ``--sim road`` (SPEC §10's sessions) the
first ``--watchers`` sessions are ``--watch-sim`` ones (bench) and the rest road, in every run.
Each round has two runs on the same server, alternating: "2-D", N sessions connect (a few at a
time: start-up is not what is measured), ``reset``, then all ``run`` at 30 fps (delta frames,
as the widget asks) from the same moment, the client measuring the gap between consecutive
frames of each session; "+3-D", the same, but the ``--watchers`` sessions also ask ``view3d``
and open the 3-D page's websocket through the proxy as a browser does (camera message first,
then every scene update is read; decoding is left out, a browser does it on its own machine).
Then a bare FastAPI endpoint sends as many frames of the same size at the same rate
(``bench_sessions.BARE_APP``): what the machine can deliver at all.

Printed per run: frames/s, gap p50/p99/max, dropped sessions, the first frame after ``run``
(p50/p99/max), CPU time per frame of the app process and of its 3-D scene process
(``server.viser3d.child``), and each process's CPU by thread (named with ``py-spy dump`` when
py-spy is installed; ``--spy PREFIX`` also records each run's stacks with it): the CPU figures
hardly depend on what else the machine runs, the gaps do. SPEC §10's bar: p99 gap ≤ 100 ms,
none dropped, first frame p50 ≤ 50 ms. On a shared machine compare the rows of one run, not
figures across runs.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import websockets

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sessions import BARE_APP, PY, ROOT, cpu_seconds, free_port, start
from bench_sessions import measure as measure_bare

sys.path.insert(0, str(ROOT))
from tests.viser.wire import camera_message


async def watch(base: str, url: str, stop: asyncio.Event, stats: dict) -> None:
    """A 3-D page: connect through the proxy, send the camera, read every update."""
    import viser
    origin = base.replace("ws://", "http://")
    async with websockets.connect(f"{base}{url.rstrip('/')}", origin=origin, max_size=None,
                                  subprotocols=[f"viser-v{viser.__version__}"]) as ws:
        await ws.send(camera_message())
        while not stop.is_set():
            try:
                data = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(data, bytes):          # a browser decodes on its own machine
                stats["viewer_frames"] += 1
                stats["viewer_bytes"] += len(data)


async def one_session(base: str, sim: str, seconds: float, fps: float, watched: bool,
                      stats: dict, gate: asyncio.Semaphore, go: asyncio.Event,
                      ready: list) -> None:
    try:
        async with gate:    # connect a few at a time: a session's start-up is not measured here
            ws = await websockets.connect(f"{base}/ws/sims/{sim}?frames=delta", max_size=2**22,
                                          open_timeout=300, ping_interval=None)
            while json.loads(await ws.recv())["type"] != "ready":
                pass
        async with ws:
            await ws.send(json.dumps({"type": "reset", "seed": 1}))
            while json.loads(await ws.recv())["type"] != "frame":
                pass
            viewer, stop = None, asyncio.Event()
            if watched:
                await ws.send(json.dumps({"type": "command", "name": "view3d"}))
                while True:
                    msg = json.loads(await ws.recv())
                    if msg["type"] == "result" and msg["name"] == "view3d":
                        break
                    if msg["type"] == "error":
                        raise RuntimeError(msg["message"])
                viewer = asyncio.ensure_future(watch(base, msg["data"]["url"], stop, stats))
            ready.append(1)
            await go.wait()                        # every session runs from the same moment
            t_run = time.perf_counter()
            await ws.send(json.dumps({"type": "run", "fps": fps}))
            last, end = None, t_run + seconds
            while True:
                raw = await ws.recv()
                now = time.perf_counter()
                msg = json.loads(raw)
                if msg["type"] == "done":        # a student starts another episode
                    await ws.send(json.dumps({"type": "reset"}))
                    await ws.send(json.dumps({"type": "run", "fps": fps}))
                    last = None
                    continue
                if msg["type"] != "frame":
                    continue
                if last is not None:
                    stats["gaps"].append(now - last)
                elif not stats["first"]:
                    stats["first"].append(now - t_run)
                last = now
                stats["frames"] += 1
                stats["bytes"] += len(raw)
                if now >= end:
                    break
            if viewer is not None:
                stop.set()
                await viewer
    except Exception as e:  # noqa: BLE001 — a dropped session is a result, not a crash
        stats["dropped"] += 1
        stats["errors"].append(repr(e)[:120])


def q(xs: list[float], p: float) -> float:
    return xs[min(len(xs) - 1, int(p * len(xs)))] * 1000 if xs else float("nan")


async def measure(base: str, sim: str, n: int, watchers: int, seconds: float, fps: float,
                  watch_sim: str, mixed: int, pids: dict[str, int],
                  spy: str | None = None) -> dict:
    per = [{"gaps": [], "first": [], "frames": 0, "bytes": 0, "dropped": 0, "errors": [],
            "viewer_frames": 0, "viewer_bytes": 0} for _ in range(n)]
    gate, go, ready = asyncio.Semaphore(8), asyncio.Event(), []
    # the first `mixed` sessions are 3-D-capable ones (watched or not, the mix is the same)
    tasks = [asyncio.ensure_future(one_session(base, watch_sim if i < mixed else sim, seconds,
                                               fps, i < watchers, s, gate, go, ready))
             for i, s in enumerate(per)]
    while len(ready) + sum(s["dropped"] for s in per) < n:
        await asyncio.sleep(0.2)
    await asyncio.sleep(1.0)                       # the 3-D pages have connected
    cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
    threads0 = {name: thread_cpu(pid) for name, pid in pids.items()}
    spies = [spy_on(pid, f"{spy}-{name}.txt", seconds) for name, pid in pids.items()] if spy else []
    go.set()
    await asyncio.gather(*tasks)
    for proc in spies:
        proc.wait()
    cpu = {name: cpu_seconds(pid) - cpu0[name] for name, pid in pids.items()}
    threads = {name: by_thread_name(pid, threads0[name], thread_cpu(pid))
               for name, pid in pids.items()}
    firsts = sorted(f for s in per for f in s["first"])
    gaps = sorted(g for s in per for g in s["gaps"])
    # the 3-D-capable sessions (watched in the +3-D runs), compared across runs
    watched = sorted(g for s in per[:max(watchers, mixed)] for g in s["gaps"])
    frames = sum(s["frames"] for s in per)
    return {"frames_per_s": frames / seconds, "seconds": seconds,
            "gap_p50_ms": q(gaps, 0.5), "gap_p99_ms": q(gaps, 0.99), "gap_max_ms": q(gaps, 1.0),
            "watched_p99_ms": q(watched, 0.99),
            "first_p50_ms": q(firsts, 0.5), "first_p99_ms": q(firsts, 0.99),
            "first_max_ms": q(firsts, 1.0), "threads": threads,
            "dropped": sum(s["dropped"] for s in per),
            "mean_frame_bytes": sum(s["bytes"] for s in per) / max(1, frames),
            "app_cpu_us_per_frame": cpu.get("app", float("nan")) / max(1, frames) * 1e6,
            "app_cpu_s": cpu.get("app", float("nan")),
            "scene_cpu_s": cpu.get("scenes", float("nan")),
            "viewer_frames_per_s": sum(s["viewer_frames"] for s in per) / seconds,
            "viewer_kb_per_s": sum(s["viewer_bytes"] for s in per) / seconds / 1024,
            "load": os.getloadavg()[0],
            "errors": [e for s in per for e in s["errors"]][:3]}


def py_spy() -> str | None:
    return shutil.which("py-spy") or shutil.which("py-spy", path=str(Path(PY).parent))


def spy_on(pid: int, out: str, seconds: float) -> subprocess.Popen:
    """``py-spy record`` of a process for ``seconds``, per thread, as collapsed stacks."""
    spy = py_spy()
    if spy is None:
        raise SystemExit("--spy needs py-spy")
    return subprocess.Popen([spy, "record", "--pid", str(pid), "--duration", str(int(seconds)),
                             "--rate", "200", "--threads", "--format", "raw", "--output", out,
                             "--nonblocking"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def thread_cpu(pid: int) -> dict[int, float]:
    """CPU seconds so far of each thread of a process (thread id → seconds)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(task.name)] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def thread_names(pid: int) -> dict[int, str]:
    """Python's names of a process's threads (``py-spy dump``, if it is installed), else {}."""
    spy = py_spy()
    if spy is None:
        return {}
    try:
        dump = subprocess.run([spy, "dump", "--pid", str(pid)], capture_output=True, text=True,
                              timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired):
        return {}
    return {int(m[1]): m[2] for m in re.finditer(r'^Thread (\d+) \([^)]*\): "([^"]*)"', dump, re.M)}


def by_thread_name(pid: int, before: dict[int, float], after: dict[int, float]) -> dict[str, float]:
    """CPU seconds between two ``thread_cpu`` readings, summed per thread name (pool threads
    together)."""
    names = thread_names(pid)
    out: dict[str, float] = {}
    for tid, t in after.items():
        name = re.sub(r"[-_]\d+(_\d+)?$", "", names.get(tid, f"thread {tid}"))
        out[name] = out.get(name, 0.0) + t - before.get(tid, 0.0)
    return {k: v for k, v in sorted(out.items(), key=lambda kv: -kv[1]) if v > 0}


def scene_process_of(app_pid: int) -> int | None:
    """The pid of the app's 3-D scene process (its child running ``server.viser3d.child``)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (entry / "cmdline").read_bytes()
        except (OSError, IndexError):
            continue
        if ppid == app_pid and b"server.viser3d.child" in cmd:
            return int(entry.name)
    return None


def line(name: str, r: dict, n: int, fps: float) -> None:
    scene = (f" | 3-D process {r['scene_cpu_s'] / r['seconds'] * 100:4.0f}% of a core"
             if r.get("scene_cpu_s") == r.get("scene_cpu_s") else "")
    print(f"{name:>6}: {r['frames_per_s']:6.0f} frames/s (ideal {n * fps:.0f}) | gap p50 "
          f"{r['gap_p50_ms']:5.1f} ms  p99 {r['gap_p99_ms']:6.1f} ms  max {r['gap_max_ms']:6.1f} ms"
          f" | dropped {r['dropped']} | app CPU {r['app_cpu_us_per_frame']:4.0f} µs/frame"
          f" ({r['app_cpu_s'] / r['seconds'] * 100:3.0f}% of a core)"
          f"{scene} | load {r['load']:.1f}", flush=True)
    if "first_p50_ms" in r:
        print(f"        first frame after run: p50 {r['first_p50_ms']:.1f} ms, p99 "
              f"{r['first_p99_ms']:.1f} ms, max {r['first_max_ms']:.1f} ms")
    for proc, threads in r.get("threads", {}).items():
        shares = ", ".join(f"{name} {t / r['seconds'] * 100:.0f}%" for name, t in threads.items()
                           if t / r["seconds"] >= 0.005)
        print(f"        {proc} threads (% of a core): {shares}")
    for e in r["errors"]:
        print("        error:", e)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--watchers", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--sim", default="road", help="the sim of the sessions (SPEC §10: road)")
    ap.add_argument("--watch-sim", default="bench", choices=("bench", "wind"),
                    help="the sim of the sessions that are (in the +3-D runs) watched in 3-D")
    ap.add_argument("--rounds", type=int, default=1, help="2-D / +3-D pairs on the same server")
    ap.add_argument("--no-bare", action="store_true", help="skip the bare WebSocket baseline")
    ap.add_argument("--spy", metavar="PREFIX",
                    help="py-spy record each run of each process to PREFIX-<run>-<process>.txt")
    ap.add_argument("--profile", metavar="FILE",
                    help="run the app under cProfile (its event loop's thread) and write the stats")
    args = ap.parse_args()
    watchers = min(args.watchers, args.sessions)
    mixed = watchers if args.sim != args.watch_sim else 0
    runs: list[tuple[str, dict]] = []

    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        models = os.environ.get("LECTURE_TEST_MODELS", str(ROOT / ".cache" / "test-models"))
        for sim_id in {args.sim, args.watch_sim}:
            warm = (f"import sims; from sims.cache import ModelCache; "
                    f"ModelCache({models!r}).load_or_train(sims.load({sim_id!r}))")
            subprocess.run([PY, "-c", warm], cwd=ROOT, check=True)
        app_code = ("import uvicorn; from pathlib import Path; from server.app import create_app; "
                    "from server.settings import Settings; from server.cli import WEBSOCKET_OPTIONS; "
                    f"app = create_app(Settings(data_dir=Path({tmp!r}), models_dir=Path({models!r}), "
                    "train_on_startup=True, start_grader=False, viser=True, freeze_heap=True)); "
                    f"uvicorn.run(app, host='127.0.0.1', port={port}, log_level='warning', "
                    "**WEBSOCKET_OPTIONS)")
        if args.profile:   # uvicorn re-raises SIGTERM after its shutdown: the stats are written then
            out = str(Path(args.profile).resolve())
            app_code = ("import cProfile, signal; _prof = cProfile.Profile(); "
                        "signal.signal(signal.SIGTERM, lambda *_: (_prof.disable(), "
                        f"_prof.dump_stats({out!r}))); _prof.enable()\n{app_code}")
        server = start([PY, "-c", app_code], port)
        base = f"ws://127.0.0.1:{port}"
        try:
            pids = {"app": server.pid}
            scenes = scene_process_of(server.pid)
            if scenes is not None:
                pids["scenes"] = scenes
            for i in range(args.rounds):
                for name, w in (("2-D", 0), ("+3-D", watchers)):
                    spy = f"{args.spy}-{i}{'-3d' if w else '-2d'}" if args.spy else None
                    runs.append((name, asyncio.run(measure(
                        base, args.sim, args.sessions, w, args.seconds, args.fps,
                        args.watch_sim, mixed, pids, spy))))
        finally:
            server.terminate()
            server.wait()

        bare = None
        if not args.no_bare:
            bare_port = free_port()
            size = max(0, int(runs[0][1]["mean_frame_bytes"]) - 60)   # the same bytes a frame
            bare_file = Path(tmp) / "bare_app.py"
            bare_file.write_text(BARE_APP)
            proc = start([PY, str(bare_file), str(size), str(bare_port)], bare_port)
            try:
                cpu0 = cpu_seconds(proc.pid)
                bare = asyncio.run(measure_bare(f"ws://127.0.0.1:{bare_port}/ws/bare",
                                                args.sessions, args.seconds, args.fps, {}))
                frames = bare["frames_per_s"] * args.seconds
                bare["app_cpu_s"] = cpu_seconds(proc.pid) - cpu0
                bare["app_cpu_us_per_frame"] = bare["app_cpu_s"] / max(1, frames) * 1e6
                bare["load"] = os.getloadavg()[0]
            finally:
                proc.terminate()
                proc.wait()

    kinds = (f"{args.sessions - mixed} {args.sim} + {mixed} {args.watch_sim}" if mixed
             else f"{args.sessions} {args.sim}")
    print(f"\n{kinds} sessions × {args.fps:g} fps for {args.seconds:g} s, delta frames, "
          f"{os.cpu_count()} cores (a shared machine: compare the rows, not the absolute figures)")
    first = max(watchers, mixed)
    for name, r in runs:
        line(name, r, args.sessions, args.fps)
        seen = (f"; the viewers got {r['viewer_frames_per_s']:.0f} scene frames/s in all "
                f"({r['viewer_frames_per_s'] / max(watchers, 1):.1f} per viewer), "
                f"{r['viewer_kb_per_s']:.0f} KiB/s" if name == "+3-D" else "")
        print(f"        the first {first} sessions' own 2-D p99 gap {r['watched_p99_ms']:.1f} ms"
              f"{seen}")
    if bare is not None:
        bare["scene_cpu_s"] = float("nan")
        line("bare", bare, args.sessions, args.fps)
    for name, r in runs:
        ok = r["gap_p99_ms"] <= 100 and r["dropped"] == 0 and r["first_p50_ms"] <= 50
        print(f"  target (p99 gap ≤ 100 ms, none dropped, first frame p50 ≤ 50 ms), {name}: "
              f"{'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
