"""Benchmark (not a test): N concurrent sim sessions at 30 fps vs a bare FastAPI WebSocket.

    .venv/bin/python tests/bench/bench_sessions.py [--sessions 200] [--seconds 10] [--sim road]
        [--frames delta|full] [--class-at-once] [--json]

``--class-at-once``: a class opening a chapter together — every session is a registered
student with its own token, all connect within one second (spread evenly), and each sends
``reset`` as soon as ``ready`` comes and ``run`` as soon as the reset's frame does; printed
beside the rest: connect → ``ready`` (SPEC: ≤ 0.5 s) and the gaps from the very first frame.

Starts the real app (uvicorn, loopback, temp data dir, the test model cache) in a
subprocess, opens N sockets that each `reset` and `run` at 30 fps, and measures on the
client side: frames/s delivered, the gap between consecutive frames of a session (p50/p99),
the first frame's latency after `run`, and dropped/closed sessions. Then it runs a bare
FastAPI endpoint that sends the same number of same-size messages at the same rate per
connection, measured the same way in the same run — the baseline of what the machine can
deliver. SPEC §10 target: 200 sessions, p99 gap ≤ 100 ms, none dropped.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import websockets

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable

BARE_APP = textwrap.dedent('''
    import asyncio, json, sys
    from fastapi import FastAPI, WebSocket
    app = FastAPI()
    SIZE = int(sys.argv[1])

    @app.websocket("/ws/bare")
    async def bare(ws: WebSocket):
        await ws.accept()
        await ws.send_text(json.dumps({"type": "ready"}))
        await ws.receive_text()                       # reset
        await ws.send_text(json.dumps({"type": "frame", "step": 0}))
        msg = json.loads(await ws.receive_text())     # run
        fps = msg.get("fps", 30)
        loop = asyncio.get_running_loop()
        nxt = loop.time(); step = 0
        pad = "x" * SIZE
        while True:
            step += 1
            await ws.send_text(json.dumps({"type": "frame", "step": step, "state": {"pad": pad}}))
            nxt += 1 / fps
            d = nxt - loop.time()
            if d > 0:
                await asyncio.sleep(d)
            else:
                nxt = loop.time(); await asyncio.sleep(0)

    if __name__ == "__main__":
        import uvicorn
        from server.cli import WEBSOCKET_OPTIONS
        uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[2]), log_level="warning",
                    **WEBSOCKET_OPTIONS)
''')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 60.0) -> None:
    end = time.time() + timeout
    while time.time() < end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"server on port {port} did not start")


async def one_session(url: str, seconds: float, fps: float, stats: dict) -> None:
    try:
        await asyncio.sleep(stats.get("delay", 0.0))
        t_connect = time.perf_counter()
        async with websockets.connect(url, max_size=2**22, open_timeout=60) as ws:
            while json.loads(await ws.recv())["type"] != "ready":
                pass
            stats["ready"].append(time.perf_counter() - t_connect)
            await ws.send(json.dumps({"type": "reset", "seed": 1, "params": stats["params"]}))
            while json.loads(await ws.recv())["type"] != "frame":
                pass
            await ws.send(json.dumps({"type": "run", "fps": fps}))
            t_run = time.perf_counter()
            last = None
            end = t_run + seconds
            while True:
                raw = await ws.recv()
                now = time.perf_counter()
                msg = json.loads(raw)
                if msg["type"] == "done":  # episode ended: start another, as a student would
                    await ws.send(json.dumps({"type": "reset"}))
                    await ws.send(json.dumps({"type": "run", "fps": fps}))
                    last = None
                    continue
                if msg["type"] != "frame":
                    continue
                if last is None:
                    if "first" not in stats["_seen"]:
                        stats["first"].append(now - t_run)
                        stats["_seen"].add("first")
                else:
                    stats["gaps"].append(now - last)
                last = now
                stats["frames"] += 1
                stats["bytes"] = max(stats["bytes"], len(raw))
                stats["total_bytes"] += len(raw)
                if now >= end:
                    break
    except Exception as e:  # noqa: BLE001 — a dropped session is a result, not a crash
        stats["dropped"] += 1
        stats["errors"].append(repr(e)[:120])


async def measure(url: str, n: int, seconds: float, fps: float, params: dict,
                  tokens: list[str] | None = None, spread: float = 0.0, pid: int = 0) -> dict:
    per = [{"gaps": [], "first": [], "ready": [], "_seen": set(), "frames": 0, "bytes": 0,
            "total_bytes": 0, "dropped": 0, "errors": [], "params": params,
            "url": url + (("&" if "?" in url else "?") + f"token={tokens[i]}" if tokens else ""),
            "delay": spread * i / max(1, n)} for i in range(n)]
    t0 = time.perf_counter()
    window: list[tuple[float, int]] = []

    async def sample_cpu() -> None:
        """The server's CPU seconds and the frames delivered before the first socket
        connects, once every session is running (its first frame in, or dropped) and again
        before the first one stops: the starts' cost per session (connect to first frame)
        and the steady state's cost per frame."""
        def mark() -> None:
            window.append((cpu_seconds(pid) if pid else 0.0, sum(s["frames"] for s in per)))
        mark()   # before the first socket connects: the starts' CPU is up to the next mark
        while not all(s["first"] or s["dropped"] for s in per):
            await asyncio.sleep(0.05)
        mark()
        started = time.perf_counter()
        await asyncio.sleep(max(0.5, seconds - (started - t0) - 0.5))
        mark()
    sampler = asyncio.ensure_future(sample_cpu())
    await asyncio.gather(*(one_session(s["url"], seconds, fps, s) for s in per))
    wall = time.perf_counter() - t0
    sampler.cancel()
    steady = start = float("nan")
    if pid and len(window) == 3 and window[2][1] > window[1][1]:
        steady = (window[2][0] - window[1][0]) / (window[2][1] - window[1][1]) * 1e6
    if pid and len(window) == 3 and steady == steady:
        # connect → ready → reset → run → first frame, per socket: the frames sent meanwhile
        # by the sessions already running are taken out at the steady cost of a frame
        meanwhile = (window[1][1] - window[0][1]) * steady * 1e-6
        start = (window[1][0] - window[0][0] - meanwhile) / n * 1e3
    gaps = sorted(g for s in per for g in s["gaps"])
    firsts = sorted(f for s in per for f in s["first"])
    readies = sorted(f for s in per for f in s["ready"])
    frames = sum(s["frames"] for s in per)

    def q(xs, p):
        return xs[min(len(xs) - 1, int(p * len(xs)))] * 1000 if xs else float("nan")

    return {"frames_per_s": sum(s["frames"] for s in per) / seconds, "wall_s": wall,
            "seconds": seconds, "steady_cpu_us_per_frame": steady,
            "start_cpu_ms_per_session": start,
            "gap_p50_ms": q(gaps, 0.5), "gap_p99_ms": q(gaps, 0.99), "gap_max_ms": q(gaps, 1.0),
            "first_frame_p50_ms": q(firsts, 0.5), "first_frame_p99_ms": q(firsts, 0.99),
            "ready_p50_ms": q(readies, 0.5), "ready_p99_ms": q(readies, 0.99),
            "dropped": sum(s["dropped"] for s in per), "frame_bytes": max(s["bytes"] for s in per),
            "mean_frame_bytes": sum(s["total_bytes"] for s in per) / max(1, frames),
            "errors": [e for s in per for e in s["errors"]][:3]}


def register(port: int, n: int) -> list[str]:
    """n students registered before the class starts (each gets its own token)."""
    import httpx
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
        out = []
        for i in range(n):
            # each from its own loopback address, as from its own laptop (per-address limits)
            r = c.post("/api/students", json={"name": f"Student {i}"},
                       headers={"X-Forwarded-For": f"127.0.{i // 250}.{i % 250 + 1}"})
            r.raise_for_status()
            out.append(r.json()["token"])
    return out


#: as ``lecture serve`` sets them before numpy loads: one BLAS thread per process (threads
#: spinning for tiny matrix products on a shared 2-core machine cost more than they give)
SERVE_ENV = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used so far (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measured(proc: subprocess.Popen, work) -> dict:
    """``work()``'s figures plus the server's CPU time over it, per frame delivered: a cost
    that, unlike the gaps, hardly depends on what else the machine is doing."""
    before = cpu_seconds(proc.pid)
    r = work()
    cpu = cpu_seconds(proc.pid) - before
    frames = r["frames_per_s"] * r["seconds"]
    r["server_cpu_s"] = cpu
    r["cpu_us_per_frame"] = cpu / frames * 1e6 if frames else float("nan")
    return r


def start(cmd: list[str], port: int, env: dict | None = None) -> subprocess.Popen:
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, **SERVE_ENV, **(env or {})},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_port(port)
    return proc


def report(name: str, r: dict, n: int, fps: float) -> None:
    print(f"{name:>6}: {r['frames_per_s']:8.0f} frames/s delivered (ideal {n * fps:.0f}) | "
          f"gap p50 {r['gap_p50_ms']:6.1f} ms  p99 {r['gap_p99_ms']:6.1f} ms  max "
          f"{r['gap_max_ms']:6.1f} ms | first frame p50 {r['first_frame_p50_ms']:.1f} ms "
          f"p99 {r['first_frame_p99_ms']:.1f} ms | ready p50 {r['ready_p50_ms']:.0f} ms p99 "
          f"{r['ready_p99_ms']:.0f} ms | dropped {r['dropped']} | "
          f"{r['mean_frame_bytes']:.0f} B/frame (max {r['frame_bytes']}) | server CPU "
          f"{r['cpu_us_per_frame']:.0f} µs/frame overall, {r['steady_cpu_us_per_frame']:.0f} "
          f"running, {r['start_cpu_ms_per_session']:.2f} ms per session's start", flush=True)
    for e in r["errors"]:
        print("        error:", e)


def gap_target_ms(fps: float) -> float:
    """SPEC §10's p99 gap bound, 100 ms; at a rate whose frames are 100 ms or more apart
    (gail's 5 fps: 200 ms) the bound cannot be read literally, so there it is 100 ms past the
    frame's due time: the interval + 100 ms."""
    interval = 1000.0 / fps if fps > 0 else 0.0
    return 100.0 if interval < 100.0 else interval + 100.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--sim", default="road")
    ap.add_argument("--params", default="{}", help='JSON params for reset, e.g. {"epsilon": 0.06}')
    ap.add_argument("--frames", default="delta", choices=("delta", "full"),
                    help="frame encoding (the widget asks for delta)")
    ap.add_argument("--class-at-once", action="store_true",
                    help="registered students, each its own token, connecting within 1 s")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON line too")
    ap.add_argument("--profile", metavar="FILE",
                    help="run the sim server under cProfile and write its stats to FILE")
    args = ap.parse_args()
    params = json.loads(args.params)

    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        models = os.environ.get("LECTURE_TEST_MODELS", str(ROOT / ".cache" / "test-models"))
        # warm the model cache first so the benchmark measures serving, not training
        subprocess.run([PY, "-c", f"import sims; from sims.cache import ModelCache; "
                        f"ModelCache({models!r}).load_or_train(sims.load({args.sim!r}))"],
                       cwd=ROOT, check=True)
        app_code = ("import sys, uvicorn; from pathlib import Path; from server.app import create_app; "
                    "from server.settings import Settings; "
                    f"app = create_app(Settings(data_dir=Path({tmp!r}), models_dir=Path({models!r}), "
                    "train_on_startup=True, start_grader=False, freeze_heap=True)); "
                    "from server.cli import WEBSOCKET_OPTIONS; "
                    f"uvicorn.run(app, host='127.0.0.1', port={port}, log_level='warning', "
                    "**WEBSOCKET_OPTIONS)")
        if args.profile:   # uvicorn re-raises SIGTERM once it has shut down: write them then
            app_code = ("import cProfile, signal; _prof = cProfile.Profile(); "
                        "signal.signal(signal.SIGTERM, lambda *_: (_prof.disable(), _prof.dump_stats("
                        f"{str(Path(args.profile).resolve())!r}), sys.exit(0))); "
                        f"_prof.enable()\n{app_code}")
        server = start([PY, "-c", app_code], port)
        try:
            # as served: the models load at start-up (train_on_startup reads the warm cache);
            # one visitor first, so the class meets a server that is up
            asyncio.run(measure(f"ws://127.0.0.1:{port}/ws/sims/{args.sim}", 1, 0.5, args.fps, params))
            tokens = register(port, args.sessions) if args.class_at_once else None
            sim = measured(server, lambda: asyncio.run(measure(
                f"ws://127.0.0.1:{port}/ws/sims/{args.sim}?frames={args.frames}",
                args.sessions, args.seconds, args.fps, params, tokens,
                spread=1.0 if args.class_at_once else 0.0, pid=server.pid)))
        finally:
            server.terminate()
            server.wait()

        bare_port = free_port()
        size = max(0, int(sim["mean_frame_bytes"]) - 60)   # the same bytes per frame
        bare_file = Path(tmp) / "bare_app.py"
        bare_file.write_text(BARE_APP)
        bare = start([PY, str(bare_file), str(size), str(bare_port)], bare_port)
        try:
            base = measured(bare, lambda: asyncio.run(measure(
                f"ws://127.0.0.1:{bare_port}/ws/bare", args.sessions, args.seconds, args.fps, {},
                spread=1.0 if args.class_at_once else 0.0, pid=bare.pid)))
        finally:
            bare.terminate()
            bare.wait()

    mode = " (a class at once: own tokens, all connecting within 1 s)" if args.class_at_once else ""
    print(f"\n{args.sessions} sessions × {args.fps:g} fps for {args.seconds:g} s, sim "
          f"{args.sim!r}, {args.frames} frames{mode}")
    report("sim", sim, args.sessions, args.fps)
    report("bare", base, args.sessions, args.fps)
    gap_bound = gap_target_ms(args.fps)
    ok = (sim["gap_p99_ms"] <= gap_bound and sim["dropped"] == 0 and sim["first_frame_p50_ms"] <= 50
          and (not args.class_at_once or sim["ready_p99_ms"] <= 500))
    print(f"target (p99 gap ≤ {gap_bound:.0f} ms, none dropped, first frame ≤ 50 ms after run"
          f"{', ready ≤ 0.5 s after connecting' if args.class_at_once else ''}): "
          f"{'met' if ok else 'NOT met'}")
    if args.json:
        print("JSON " + json.dumps({"sim": args.sim, "sessions": args.sessions, "fps": args.fps,
                                    "class_at_once": args.class_at_once, "frames": args.frames,
                                    "result": sim, "bare": base, "met": ok}))


if __name__ == "__main__":
    main()
