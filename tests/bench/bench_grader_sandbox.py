"""Benchmark (not a test): fully sandboxed grading runs vs a fresh interpreter per submission.

    .venv/bin/python tests/bench/bench_grader_sandbox.py [--runs 300] [--concurrency 16]

A "run" is one whole small submission: fork a confined child from the zygote, load the code,
make three calls with small arrays, close. The baseline is what a grader without a zygote
would pay at least: ``python -c "import numpy"`` per submission (no sandbox at all). Both are
measured in the same process, serially and with N threads at once; we print p50/p99 latency
and runs per second. SPEC §10 wants the sandbox >= 3x faster than the baseline.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from server.grader import Grader  # noqa: E402

CODE = (
    "import numpy as np\n"
    "def aggregate(D_obs, D_act, new_obs, new_act):\n"
    "    return np.concatenate([D_obs, new_obs]), np.concatenate([D_act, new_act])\n"
)
A, B = np.random.rand(50, 4), np.random.rand(50, 2)


def sandbox_run(grader: Grader) -> float:
    t0 = time.perf_counter()
    with grader.session(CODE) as child:
        for _ in range(3):
            child.call("aggregate", A, B, A[:10], B[:10])
    return time.perf_counter() - t0


def fresh_python_run(_grader=None) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import numpy"], check=True,
                   env={"OPENBLAS_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    return time.perf_counter() - t0


def measure(fn, grader, runs: int, concurrency: int) -> dict:
    t0 = time.perf_counter()
    if concurrency == 1:
        times = [fn(grader) for _ in range(runs)]
    else:
        with ThreadPoolExecutor(concurrency) as pool:
            times = list(pool.map(lambda _: fn(grader), range(runs)))
    total = time.perf_counter() - t0
    times.sort()
    return {"p50_ms": 1e3 * statistics.median(times), "p99_ms": 1e3 * times[int(0.99 * (len(times) - 1))],
            "per_s": runs / total}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--concurrency", type=int, default=16)
    args = ap.parse_args()
    grader = Grader()
    grader.start()
    status = grader.status()
    if not status["available"]:
        sys.exit(f"grader unavailable: {status['reason']}")
    print("layers:", ", ".join(k for k, v in status["layers"].items() if v))
    for _ in range(20):
        sandbox_run(grader)
    base_runs = max(20, args.runs // 5)
    rows = [
        ("sandbox, serial", measure(sandbox_run, grader, args.runs, 1)),
        (f"sandbox, {args.concurrency} threads", measure(sandbox_run, grader, args.runs, args.concurrency)),
        ("python -c 'import numpy', serial", measure(fresh_python_run, None, base_runs, 1)),
        (f"python -c 'import numpy', {args.concurrency} threads",
         measure(fresh_python_run, None, base_runs, args.concurrency)),
    ]
    grader.stop()
    for name, r in rows:
        print(f"{name:42s} p50 {r['p50_ms']:7.1f} ms   p99 {r['p99_ms']:7.1f} ms   {r['per_s']:7.1f} runs/s")
    print(f"speed-up (runs/s, {args.concurrency} threads): {rows[1][1]['per_s'] / rows[3][1]['per_s']:.1f}x")


if __name__ == "__main__":
    main()
