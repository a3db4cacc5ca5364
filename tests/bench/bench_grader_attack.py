"""Benchmark (not a test): the server under a submission that attacks the *parent*.

    .venv/bin/python tests/bench/bench_grader_attack.py [--seconds 20] [--payload counted|legacy|direct|all]

Starts the real app (uvicorn subprocess, real sandboxed grader, temp data dir) and measures,
quiet and then while one attacker submits to gail-reward back to back:

* ``/healthz`` latency (p50/p95), polled every 20 ms: the event loop every user shares;
* an honest student's gail-reward grade (the reference), latency and score.

The attacker's submission replaces the child-side encoder so that every reply is a prebuilt
frame of tiny JSON containers: ``counted`` sizes it just under the per-call frame cap (~5 000
containers, refused by the decoder's count), ``legacy`` is the attack as first reported (1.2 MB,
400 000 containers, through the child's encoder), ``direct`` writes a 1.2 MB / 400 000-container
frame straight to the result pipe (refused from its header). Before the decoding bound, one
such reply cost the server ~0.7 s of CPU under the GIL. The per-student rate limit is raised
for the run (a worst case: an attacker with many accounts); everything else is as served.
Target (issue #7): /healthz p95 under attack within 2× its quiet value; honest grades unharmed.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.bench.bench_grading import free_port, wait_until_grading  # noqa: E402

ATTACK = {
    "counted": '''
import sys
P = sys.modules["grader.protocol"]
FRAME = ('{"ok":true,"value":[' + ",".join(["[]"] * 5000) + '],"stdout":"","cpu":0}').encode()
_dumps = P.dumps
def _fake(msg, cap=None):
    return FRAME if isinstance(msg, dict) and "value" in msg else _dumps(msg, cap)
P.dumps = _fake
def discriminator(z, w, b):
    return z[:, 0]
def reward(D):
    return D
''',
    # the attack as first reported: 1.2 MB of containers through the child's own encoder
    "legacy": '''
import sys
P = sys.modules["grader.protocol"]
FRAME = ('{"ok":true,"value":[' + ",".join(["[]"] * 400000) + '],"stdout":"","cpu":0}').encode()
_dumps = P.dumps
def _fake(msg, cap=None):
    return FRAME if isinstance(msg, dict) and "value" in msg else _dumps(msg, cap)
P.dumps = _fake
def discriminator(z, w, b):
    return z[:, 0]
def reward(D):
    return D
''',
    "direct": '''
import os, struct, time
FRAME = ('{"ok":true,"value":[' + ",".join(["[]"] * 400000) + ']}').encode()
def discriminator(z, w, b):
    os.write(4, struct.pack(">I", len(FRAME)) + FRAME)
    time.sleep(1)
def reward(D):
    return D
''',
}


def serve(port: int, data_dir: str) -> None:
    import uvicorn

    from server.app import create_app
    from server.labs.service import LabService
    from server.settings import Settings

    settings = Settings(data_dir=Path(data_dir), train_on_startup=False, viser=False,
                        start_grader=True, rate_limit_per_minute=1_000_000,
                        instructor_token="bench-instructor")
    app = create_app(settings)
    try:  # the attacker is not throttled by its own budgets: the worst case for everyone else
        app.state.lab_service = LabService(1_000_000, student_seconds=1e9, address_seconds=1e9)
    except TypeError:  # an older service without those budgets
        app.state.lab_service = LabService(1_000_000)
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)


def start_server(data_dir: str):
    port = free_port()
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(port), data_dir], cwd=ROOT)
    return proc, wait_until_grading(proc, f"http://127.0.0.1:{port}")


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return 1e3 * xs[min(len(xs) - 1, int(q * (len(xs) - 1)))] if xs else float("nan")


async def measure(base: str, seconds: float, attack: str | None) -> dict:
    import httpx
    ref = (ROOT / "labs" / "gail-reward" / "reference.py").read_text()
    async with httpx.AsyncClient(base_url=base, timeout=60) as http:
        async def token(name):
            r = await http.post("/api/students", json={"name": name})
            return {"Authorization": f"Bearer {r.json()['token']}"}

        honest, attacker = await token("honest"), await token("attacker")
        stop = time.perf_counter() + seconds
        health, grades, scores, attacks = [], [], [], {}

        async def poll():
            while time.perf_counter() < stop:
                t0 = time.perf_counter()
                await http.get("/healthz")
                health.append(time.perf_counter() - t0)
                await asyncio.sleep(0.02)

        async def grade():
            while time.perf_counter() < stop:
                t0 = time.perf_counter()
                r = await http.post("/api/labs/gail-reward/submissions", json={"code": ref},
                                    headers=honest)
                grades.append(time.perf_counter() - t0)
                scores.append(r.json().get("score") if r.status_code == 201 else r.status_code)
                await asyncio.sleep(0.3)

        async def attack_loop():
            while time.perf_counter() < stop:
                r = await http.post("/api/labs/gail-reward/submissions",
                                    json={"code": ATTACK[attack]}, headers=attacker)
                key = r.json()["tests"][0]["output"][:60] if r.status_code == 201 else r.status_code
                attacks[key] = attacks.get(key, 0) + 1

        await asyncio.gather(poll(), grade(), *([attack_loop()] if attack else []))
    return {"health_p50": pct(health, 0.5), "health_p95": pct(health, 0.95),
            "grade_p50": pct(grades, 0.5), "grade_max": pct(grades, 1.0),
            "honest_scores": sorted(set(map(str, scores))), "grades": len(grades),
            "attacks": sum(attacks.values()), "attack_results": attacks}


def load() -> str:
    return f"{os.getloadavg()[0]:.1f}"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--serve":
        serve(int(sys.argv[2]), sys.argv[3])
        return
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--payload", default="all", choices=("counted", "legacy", "direct", "all"))
    args = p.parse_args()
    payloads = list(ATTACK) if args.payload == "all" else [args.payload]
    with tempfile.TemporaryDirectory(prefix="bench-attack-") as data_dir:
        proc, base = start_server(data_dir)
        try:
            print(f"{os.cpu_count()} CPUs · {args.seconds:g} s per phase · load {load()} at start",
                  flush=True)
            quiet = asyncio.run(measure(base, args.seconds, None))
            rows = [("quiet", quiet)]
            for payload in payloads:
                rows.append((f"attack:{payload}", asyncio.run(measure(base, args.seconds, payload))))
            for name, r in rows:
                print(f"  {name:15s} /healthz p50 {r['health_p50']:6.1f} ms  p95 {r['health_p95']:7.1f} ms"
                      f" · honest gail grade p50 {r['grade_p50']:6.0f} ms max {r['grade_max']:6.0f} ms"
                      f" (n={r['grades']}, scores {', '.join(r['honest_scores'])})"
                      + (f" · attacker submissions {r['attacks']}" if r["attacks"] else ""),
                      flush=True)
                if r["attack_results"]:
                    for k, v in r["attack_results"].items():
                        print(f"      {v:4d} × {k}")
            for name, r in rows[1:]:
                ratio = r["health_p95"] / quiet["health_p95"]
                print(f"  {name}: /healthz p95 {ratio:.2f}× quiet "
                      f"({'OK' if ratio <= 2 else 'MISSED'}, target ≤ 2×) · load {load()}")
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


if __name__ == "__main__":
    main()
