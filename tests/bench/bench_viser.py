"""Benchmark (not a test): the 2-D frame gaps of N sim sessions, without and with 20 of them
also watched in 3-D through Viser (SPEC §9, §10).

    .venv/bin/python tests/bench/bench_viser.py [--sessions 200] [--watchers 20] [--seconds 10]
                                                [--sim road] [--watch-sim bench]

Starts the real app (uvicorn, loopback, temp data dir, the test model cache, Viser on) in a
subprocess. Run A: N sessions connect (a few at a time: start-up is not what is measured),
`reset`, then all `run` at 30 fps from the same moment; the client measures the gap between
consecutive frames of each session. With `--sim road` (SPEC §10's sessions) the first
`--watchers` sessions are `--watch-sim` ones (bench), in both runs. Run B, same server, same
sessions: those `--watchers` also ask `view3d` and open the 3-D page's websocket through the proxy, as a browser
does (camera message first, then every scene update is read; decoding is left out, as a
browser does it on its own machine). Both runs print
side by side; SPEC §10's bar is a p99 gap ≤ 100 ms with none dropped. Measured on a shared
machine the absolute figures move with its load: compare A and B from the same run.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import websockets

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sessions import PY, ROOT, free_port, report, start

sys.path.insert(0, str(ROOT))
from tests.viser.wire import camera_message


async def watch(base: str, ws_sim, url: str, stop: asyncio.Event, stats: dict) -> None:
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
            ws = await websockets.connect(f"{base}/ws/sims/{sim}", max_size=2**22,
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
                viewer = asyncio.ensure_future(watch(base, ws, msg["data"]["url"], stop, stats))
            ready.append(1)
            await go.wait()                        # every session runs from the same moment
            await ws.send(json.dumps({"type": "run", "fps": fps}))
            last, end = None, time.perf_counter() + seconds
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
                last = now
                stats["frames"] += 1
                stats["bytes"] = max(stats["bytes"], len(raw))
                if now >= end:
                    break
            if viewer is not None:
                stop.set()
                await viewer
    except Exception as e:  # noqa: BLE001 — a dropped session is a result, not a crash
        stats["dropped"] += 1
        stats["errors"].append(repr(e)[:120])


async def measure(base: str, sim: str, n: int, watchers: int, seconds: float, fps: float,
                  watch_sim: str, mixed: int) -> dict:
    per = [{"gaps": [], "frames": 0, "bytes": 0, "dropped": 0, "errors": [],
            "viewer_frames": 0, "viewer_bytes": 0} for _ in range(n)]
    gate, go, ready = asyncio.Semaphore(8), asyncio.Event(), []
    # the first `mixed` sessions are 3-D-capable ones (watched or not, the mix is the same)
    tasks = [asyncio.ensure_future(one_session(base, watch_sim if i < mixed else sim, seconds,
                                               fps, i < watchers, s, gate, go, ready))
             for i, s in enumerate(per)]
    while len(ready) + sum(s["dropped"] for s in per) < n:
        await asyncio.sleep(0.2)
    await asyncio.sleep(1.0)                       # the 3-D pages have connected
    go.set()
    await asyncio.gather(*tasks)

    def q(xs, p):
        return xs[min(len(xs) - 1, int(p * len(xs)))] * 1000 if xs else float("nan")

    gaps = sorted(g for s in per for g in s["gaps"])
    watched = sorted(g for s in per[:watchers] for g in s["gaps"])
    return {"frames_per_s": sum(s["frames"] for s in per) / seconds,
            "gap_p50_ms": q(gaps, 0.5), "gap_p99_ms": q(gaps, 0.99), "gap_max_ms": q(gaps, 1.0),
            "watched_p99_ms": q(watched, 0.99),
            "first_frame_p50_ms": float("nan"), "first_frame_p99_ms": float("nan"),
            "dropped": sum(s["dropped"] for s in per), "frame_bytes": max(s["bytes"] for s in per),
            "viewer_frames_per_s": sum(s["viewer_frames"] for s in per) / seconds,
            "viewer_kb_per_s": sum(s["viewer_bytes"] for s in per) / seconds / 1024,
            "errors": [e for s in per for e in s["errors"]][:3]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--watchers", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--sim", default="road", help="the sim of the sessions (SPEC §10: road)")
    ap.add_argument("--watch-sim", default="bench", choices=("bench", "wind"),
                    help="the sim of the sessions that are (in run B) watched in 3-D")
    args = ap.parse_args()
    watchers = min(args.watchers, args.sessions)
    mixed = watchers if args.sim != args.watch_sim else 0

    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        models = os.environ.get("LECTURE_TEST_MODELS", str(ROOT / ".cache" / "test-models"))
        for sim_id in {args.sim, args.watch_sim}:
            warm = (f"import sims; from sims.cache import ModelCache; "
                    f"ModelCache({models!r}).load_or_train(sims.load({sim_id!r}))")
            subprocess.run([PY, "-c", warm], cwd=ROOT, check=True)
        app_code = ("import uvicorn; from pathlib import Path; from server.app import create_app; "
                    "from server.settings import Settings; "
                    f"app = create_app(Settings(data_dir=Path({tmp!r}), models_dir=Path({models!r}), "
                    "train_on_startup=False, start_grader=False, viser=True)); "
                    f"uvicorn.run(app, host='127.0.0.1', port={port}, log_level='warning', "
                    "ws_max_size=1048576)")
        server = start([PY, "-c", app_code], port)
        base = f"ws://127.0.0.1:{port}"
        try:
            alone = asyncio.run(measure(base, args.sim, args.sessions, 0, args.seconds, args.fps,
                                        args.watch_sim, mixed))
            with_3d = asyncio.run(measure(base, args.sim, args.sessions, watchers, args.seconds,
                                          args.fps, args.watch_sim, mixed))
        finally:
            server.terminate()
            server.wait()

    load = os.getloadavg()
    kinds = (f"{args.sessions - mixed} {args.sim} + {mixed} {args.watch_sim}" if mixed
             else f"{args.sessions} {args.sim}")
    print(f"\n{kinds} sessions × {args.fps:g} fps for {args.seconds:g} s; "
          f"load average {load[0]:.1f} on {os.cpu_count()} cores (a shared machine: compare "
          "the two rows, not the absolute figures)")
    report("2-D", alone, args.sessions, args.fps)
    report("+3-D", with_3d, args.sessions, args.fps)
    print(f"  with {watchers} watched in 3-D: their own 2-D p99 gap "
          f"{with_3d['watched_p99_ms']:.1f} ms; the viewers got "
          f"{with_3d['viewer_frames_per_s']:.0f} scene updates/s in all "
          f"({with_3d['viewer_frames_per_s'] / max(watchers, 1):.1f} per viewer, ≤ 30 by design), "
          f"{with_3d['viewer_kb_per_s']:.0f} KiB/s")
    for name, r in (("2-D alone", alone), ("with 3-D", with_3d)):
        ok = r["gap_p99_ms"] <= 100 and r["dropped"] == 0
        print(f"  target (p99 gap ≤ 100 ms, none dropped), {name}: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
