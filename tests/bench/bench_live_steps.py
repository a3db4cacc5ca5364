"""What a live step and an evaluate cost, per sim and method: the figures behind the live
session budget (200 sessions at 30 fps share one core, so a step should cost well under
0.1 ms). Prints a table; asserts nothing. Run: ``.venv/bin/python tests/bench/bench_live_steps.py``
(uses the test model cache; CPU time, since the machine may be shared).

``--sessions N`` measures instead the whole frame path in process: N ``SimSession``s of each
sim at 30 fps over an in-memory socket (no network, no client), all sent ``reset`` and
``run`` at once — the server's CPU per frame delivered (process time), the first frame's
delay after ``run`` and the gaps between frames, on the loop's clock. The heap is frozen
after each model load, as in a served process (``server.heap``).
"""
from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import sims  # noqa: E402
from server.heap import freeze_long_lived  # noqa: E402
from sims.cache import ModelCache  # noqa: E402

MODELS = Path(os.environ.get("LECTURE_TEST_MODELS", ROOT / ".cache" / "test-models"))
STEPS = {"gail": 5}
EVALUATE = {"road": {"episodes": 200}, "bounds": {"episodes": 1000, "max_horizon": 80},
            "rock": {"episodes": 200}, "wind": {"episodes": 200}, "gail": {"rounds": 30},
            "denoise": {"samples": 1000}, "bench": {"episodes": 200}}


def step_cost(sim, params: dict, n: int) -> float:
    """CPU seconds per live step over ``n`` steps (episodes restarted as they end)."""
    sim.reset(params, 0)
    t0, done = time.process_time(), 0
    while done < n:
        if sim.done:
            sim.reset(params, done)
        sim.step()
        done += 1
    return (time.process_time() - t0) / n


def steps_and_evaluates() -> None:
    cache = ModelCache(MODELS)
    print(f"{'sim':8} {'params':32} {'µs / step':>10}")
    for sim_id, cls in sims.all_sims().items():
        sim = cls(cache.load_or_train(cls))
        choice = next((k for k, p in cls.params.items() if p.choices), None)
        variants = [{choice: c} for c in cls.params[choice].choices] if choice else [{}]
        for params in variants:
            cost = step_cost(sim, params, STEPS.get(sim_id, 400))
            print(f"{sim_id:8} {str(params):32} {cost * 1e6:10.1f}")
        t0 = time.process_time()
        sim.command("evaluate", EVALUATE[sim_id])
        print(f"{sim_id:8} {'evaluate ' + str(EVALUATE[sim_id]):32} "
              f"{time.process_time() - t0:9.2f} s")


async def sessions(cls, models, n: int, seconds: float, fps: float) -> dict:
    """n sessions of ``cls`` over in-memory sockets: reset and run sent to all at once."""
    from starlette.websockets import WebSocket

    from server.sessions import SimSession

    loop = asyncio.get_running_loop()
    firsts: list[float] = []
    gaps: list[float] = []
    count = {"frames": 0}

    async def models_for(sim_id, progress=None):
        return models

    def socket() -> tuple[asyncio.Queue, WebSocket, dict]:
        inbox: asyncio.Queue = asyncio.Queue()
        inbox.put_nowait({"type": "websocket.connect"})
        seen: dict = {"ran": None, "last": None, "ready": False, "reset": False}

        async def send(msg: dict) -> None:
            text = msg.get("text")
            if text is None:
                return
            now = loop.time()
            if text.startswith('{"type":"ready"'):
                seen["ready"] = True
            elif text.startswith('{"type":"frame"'):
                if seen["ran"] is None:          # the reset's frame
                    seen["reset"] = True
                    return
                count["frames"] += 1
                if seen["last"] is None:
                    firsts.append(now - seen["ran"])
                else:
                    gaps.append(now - seen["last"])
                seen["last"] = now
            elif text.startswith('{"type":"done"'):   # a new episode, as a student would
                seen["last"] = None
                inbox.put_nowait(_text('{"type":"reset"}'))
                inbox.put_nowait(_text(f'{{"type":"run","fps":{fps}}}'))
                seen["ran"] = now

        async def receive() -> dict:
            return await inbox.get()

        scope = {"type": "websocket", "path": "/", "headers": [], "query_string": b""}
        return inbox, WebSocket(scope, receive, send), seen

    opened = [socket() for _ in range(n)]
    tasks = [asyncio.ensure_future(SimSession(ws, cls, models_for, frames="delta").serve())
             for _, ws, _ in opened]
    while not all(seen["ready"] for _, _, seen in opened):
        await asyncio.sleep(0.01)
    for inbox, _, _ in opened:
        inbox.put_nowait(_text('{"type":"reset","seed":1}'))
    while not all(seen["reset"] for _, _, seen in opened):
        await asyncio.sleep(0.001)
    now = loop.time()
    for inbox, _, seen in opened:               # every class presses Run at once
        seen["ran"] = now
        inbox.put_nowait(_text(f'{{"type":"run","fps":{fps}}}'))
    await asyncio.sleep(1.0)
    f0, c0 = count["frames"], time.process_time()
    await asyncio.sleep(seconds)
    f1, c1 = count["frames"], time.process_time()
    for inbox, _, _ in opened:
        inbox.put_nowait({"type": "websocket.disconnect", "code": 1000})
    await asyncio.gather(*tasks, return_exceptions=True)
    firsts.sort()
    gaps.sort()

    def q(xs: list[float], p: float) -> float:
        return xs[min(len(xs) - 1, int(p * len(xs)))] * 1e3 if xs else float("nan")
    return {"cpu_us_per_frame": (c1 - c0) / max(1, f1 - f0) * 1e6,
            "frames_per_s": (f1 - f0) / seconds, "first_p50_ms": q(firsts, 0.5),
            "first_p99_ms": q(firsts, 0.99), "gap_p99_ms": q(gaps, 0.99)}


def _text(text: str) -> dict:
    return {"type": "websocket.receive", "text": text}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=0,
                    help="measure N in-process sessions per sim instead (e.g. 200)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--sim", action="append", help="only these sims (repeatable)")
    args = ap.parse_args()
    if not args.sessions:
        steps_and_evaluates()
        return
    cache = ModelCache(MODELS)
    print(f"{args.sessions} in-process sessions × {args.fps:g} fps, {args.seconds:g} s each "
          f"(load average {os.getloadavg()[0]:.1f})")
    for sim_id in args.sim or [s for s in sims.all_sims() if s != "gail"]:
        cls = sims.load(sim_id)
        models = cache.load_or_train(cls)
        freeze_long_lived()        # as a served process does after start-up and each model load
        r = asyncio.run(sessions(cls, models, args.sessions, args.seconds, args.fps))
        print(f"{sim_id:8} {r['cpu_us_per_frame']:6.1f} µs CPU a frame | {r['frames_per_s']:6.0f}"
              f" frames/s | first frame p50 {r['first_p50_ms']:6.1f} ms p99 "
              f"{r['first_p99_ms']:6.1f} ms | gap p99 {r['gap_p99_ms']:6.1f} ms", flush=True)


if __name__ == "__main__":
    main()
