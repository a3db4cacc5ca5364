"""``lecture train``: every sim's models trained and cached, one progress bar per sim.

Each sim trains single-threaded (its ``train`` pins torch to one thread), so on a machine with
several cores the sims train side by side in worker processes (``--jobs``, default: up to two).
The workers are spawned, not forked, and send their progress to this process over a queue;
the longest trainings are handed out first so the last one to finish is not a long one.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import queue
import sys
import time
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

#: sims whose training takes longest (about a minute and a half on one core): started first
LONG_FIRST = ("bench", "denoise", "road", "rock")

BAR_FORMAT = "{desc} {percentage:3.0f}%|{bar:24}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"


def default_jobs() -> int:
    return max(1, min(2, len(os.sched_getaffinity(0))))


def order(ids: list[str]) -> list[str]:
    """The sims to train, longest first (the rest in the order given)."""
    first = [s for s in LONG_FIRST if s in ids]
    return first + [s for s in ids if s not in first]


def train_one(sim_id: str, root: str, updates: Any) -> float:
    """Train (or load) one sim's models into the cache at ``root``; progress goes to
    ``updates.put((sim_id, task, done, total))``. Returns the seconds it took."""
    import sims
    from sims.cache import ModelCache

    cls = sims.load(sim_id)
    cache = ModelCache(Path(root))
    if cache.is_cached(cls):
        updates.put((sim_id, "cached", 0, 0))
    t0 = time.perf_counter()

    def progress(task: str, done: int, total: int, data: dict | None = None) -> None:
        updates.put((sim_id, task, done, total))

    cache.load_or_train(cls, progress)
    return time.perf_counter() - t0


class _Bars:
    """One tqdm bar per sim, fed with (sim_id, task, done, total) updates."""

    def __init__(self, ids: list[str]):
        from tqdm import tqdm

        self.bars = {s: tqdm(total=1, desc=f"{s:8s}", unit="step", mininterval=0.5,
                             bar_format=BAR_FORMAT, position=i, file=sys.stdout)
                     for i, s in enumerate(ids)}
        self.cached: set[str] = set()

    def update(self, sim_id: str, task: str, done: int, total: int) -> None:
        bar = self.bars[sim_id]
        if task == "cached":
            self.cached.add(sim_id)
            return
        if bar.total != max(total, 1):
            bar.reset(total=max(total, 1))
        bar.set_postfix_str(task[:40], refresh=False)
        bar.update(max(0, done - bar.n))  # tqdm repaints at most every mininterval

    def finish(self, sim_id: str, seconds: float) -> None:
        bar = self.bars[sim_id]
        bar.update(bar.total - bar.n)
        done = "cached" if sim_id in self.cached else f"done in {seconds:.1f} s"
        bar.set_postfix_str(done, refresh=False)
        bar.close()          # its clock stops here

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


class _Inline:
    """The queue interface for training in this process: updates go straight to the bars."""

    def __init__(self, bars: _Bars):
        self.bars = bars

    def put(self, item: tuple[str, str, int, int]) -> None:
        self.bars.update(*item)


def train_all(ids: list[str], root: Path, jobs: int) -> float:
    """Train ``ids`` into ``root`` with ``jobs`` worker processes (1: in this process).
    Returns the wall-clock seconds; a worker's exception is raised here."""
    ids = order(ids)
    bars = _Bars(ids)
    start = time.perf_counter()
    try:
        if jobs <= 1 or len(ids) == 1:
            for sim_id in ids:
                bars.finish(sim_id, train_one(sim_id, str(root), _Inline(bars)))
        else:
            _train_in_workers(ids, root, jobs, bars)
    finally:
        bars.close()
    return time.perf_counter() - start


def _train_in_workers(ids: list[str], root: Path, jobs: int, bars: _Bars) -> None:
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, \
            ProcessPoolExecutor(max_workers=min(jobs, len(ids)), mp_context=ctx) as pool:
        updates = manager.Queue()
        futures: dict[Future, str] = {pool.submit(train_one, s, str(root), updates): s
                                      for s in ids}
        pending = set(futures)
        while pending:
            try:
                bars.update(*updates.get(timeout=0.2))
                continue
            except queue.Empty:
                pass
            for fut in [f for f in pending if f.done()]:
                pending.discard(fut)
                while True:          # the worker's last updates before its result
                    try:
                        bars.update(*updates.get_nowait())
                    except queue.Empty:
                        break
                bars.finish(futures[fut], fut.result())
