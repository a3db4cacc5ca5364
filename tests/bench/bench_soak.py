"""Benchmark (not a test): the soak row of SPEC §10 — 200 sim sessions for ten minutes plus a
steady trickle of lab submissions, on one server.

    .venv/bin/python tests/bench/bench_soak.py [--minutes 10] [--sessions 200] [--every 2]

Starts the real app (uvicorn in a subprocess, temp data dir, the test model cache, the real
sandboxed grader), opens the sessions spread over the sims (all but gail, at 30 fps, delta
frames as the widget asks; each episode restarted when it ends) and submits the
``mean-vs-mode`` reference solution every ``--every`` seconds. Printed: p99 frame gap per
minute, grading latency p50/p99, the server's resident memory after the first minute and at
the end (SPEC: grows < 10 %), dropped sessions (SPEC: none)."""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import httpx
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sessions import PY, ROOT, free_port, start  # noqa: E402

SIMS = ("road", "bounds", "rock", "wind", "denoise", "bench")
#: students the submissions rotate over
SUBMITTERS = 5


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def q(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))] * 1000 if xs else float("nan")


async def session(url: str, until: float, gaps: dict, out: dict) -> None:
    try:
        async with websockets.connect(url, max_size=2**22, open_timeout=120) as ws:
            while json.loads(await ws.recv())["type"] != "ready":
                pass
            await ws.send(json.dumps({"type": "reset"}))
            await ws.send(json.dumps({"type": "run", "fps": 30}))
            last = None
            while time.monotonic() < until:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 30))
                now = time.monotonic()
                if msg["type"] == "done":
                    await ws.send(json.dumps({"type": "reset"}))
                    await ws.send(json.dumps({"type": "run", "fps": 30}))
                    last = None
                elif msg["type"] == "frame":
                    if last is not None:
                        gaps.setdefault(int((now - out["t0"]) // 60), []).append(now - last)
                    last = now
    except Exception as e:  # noqa: BLE001 — a dropped session is a result
        out["dropped"] += 1
        out["errors"].append(repr(e)[:120])


async def trickle(base: str, until: float, every: float, lat: list, out: dict) -> None:
    code = (ROOT / "labs" / "mean-vs-mode" / "reference.py").read_text()
    async with httpx.AsyncClient(base_url=base, timeout=60) as http:
        # a few students taking turns, so no one student's per-minute limits are what is measured
        tokens = [(await http.post("/api/students", json={"name": f"soak {i}"})).json()["token"]
                  for i in range(SUBMITTERS)]
        k = 0
        while time.monotonic() < until:
            t = time.monotonic()
            try:
                r = await http.post("/api/labs/mean-vs-mode/submissions", json={"code": code},
                                    headers={"Authorization": f"Bearer {tokens[k % SUBMITTERS]}"})
                status = r.status_code
            except httpx.HTTPError:
                status = 0
            k += 1
            if status == 201:
                lat.append(time.monotonic() - t)
            elif status == 429:
                out["grading_refused"] += 1
            else:
                out["grading_errors"] += 1
            await asyncio.sleep(max(0.0, every - (time.monotonic() - t)))


async def soak(port: int, pid: int, args) -> dict:
    out = {"dropped": 0, "errors": [], "grading_errors": 0, "grading_refused": 0,
           "t0": time.monotonic(), "load_start": os.getloadavg()[0]}
    until = out["t0"] + args.minutes * 60
    gaps: dict[int, list[float]] = {}
    lat: list[float] = []
    tasks = [asyncio.ensure_future(session(
        f"ws://127.0.0.1:{port}/ws/sims/{SIMS[i % len(SIMS)]}?frames=delta", until, gaps, out))
        for i in range(args.sessions)]
    tasks.append(asyncio.ensure_future(trickle(f"http://127.0.0.1:{port}", until, args.every,
                                               lat, out)))
    await asyncio.sleep(min(60, args.minutes * 30))
    out["rss_start_kb"] = rss_kb(pid)
    await asyncio.gather(*tasks)
    out["rss_end_kb"] = rss_kb(pid)
    out["load_end"] = os.getloadavg()[0]
    out["gap_p99_by_minute_ms"] = [round(q(gaps[m], 0.99), 1) for m in sorted(gaps)]
    out["gap_p99_ms"] = q([g for m in gaps.values() for g in m], 0.99)
    out["grading_p50_ms"], out["grading_p99_ms"] = q(lat, 0.5), q(lat, 0.99)
    out["submissions"] = len(lat)
    out["rss_growth_pct"] = 100 * (out["rss_end_kb"] / max(1, out["rss_start_kb"]) - 1)
    del out["t0"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--every", type=float, default=2.0, help="seconds between submissions")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    models = os.environ.get("LECTURE_TEST_MODELS", str(ROOT / ".cache" / "test-models"))
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        app_code = ("import uvicorn; from pathlib import Path; from server.app import create_app; "
                    "from server.settings import Settings; "
                    f"app = create_app(Settings(data_dir=Path({tmp!r}), models_dir=Path({models!r}), "
                    "train_on_startup=False, viser=False, rate_limit_per_minute=100000)); "
                    f"uvicorn.run(app, host='127.0.0.1', port={port}, log_level='warning')")
        server = start([PY, "-c", app_code], port)
        try:
            r = asyncio.run(soak(port, server.pid, args))
        finally:
            server.terminate()
            server.wait()
    print(f"\nsoak: {args.sessions} sessions ({', '.join(SIMS)}) at 30 fps + a submission every "
          f"{args.every:g} s, {args.minutes:g} min")
    print(f"  frame gap p99 {r['gap_p99_ms']:.1f} ms (per minute: {r['gap_p99_by_minute_ms']}) | "
          f"dropped {r['dropped']} | grading p50 {r['grading_p50_ms']:.0f} ms p99 "
          f"{r['grading_p99_ms']:.0f} ms over {r['submissions']} ({r['grading_errors']} errors, "
          f"{r['grading_refused']} refused with 429) | "
          f"RSS {r['rss_start_kb'] / 1024:.0f} → {r['rss_end_kb'] / 1024:.0f} MB "
          f"({r['rss_growth_pct']:+.1f} %)")
    print(f"  load average {r['load_start']:.1f} → {r['load_end']:.1f} on {os.cpu_count()} CPUs")
    for e in r["errors"][:3]:
        print("  error:", e)
    ok = r["dropped"] == 0 and r["rss_growth_pct"] < 10
    print(f"target (RSS grows < 10 %, no session dropped): {'met' if ok else 'NOT met'}")
    if args.json:
        print("JSON " + json.dumps({**r, "met": ok}))


if __name__ == "__main__":
    main()
