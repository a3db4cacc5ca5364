"""The long-lived heap kept out of the cyclic garbage collector's way.

A served process holds about a quarter of a million tracked objects that live as long as it
does: torch's and numpy's modules, the app, the loaded models. A full collection walks them
all (≈ 150 ms on the 2-core target), and a class opening its sims together allocates enough
to trigger one within its first second: every session's frames stall behind it. Moving that
heap to the collector's permanent generation (``gc.freeze``) takes it out of the walk; a full
collection then costs what the sessions' own objects cost (≈ 20–30 ms at 200 sessions).

Frozen objects are still freed by reference counting, but cycles among them stay until the
process ends: so garbage is collected first, and what is frozen is what was alive at start-up
and after each model load — objects kept for the process's life anyway. Served processes
only (``Settings.freeze_heap``): a test process makes hundreds of apps and must free them.
"""
from __future__ import annotations

import gc


def freeze_long_lived() -> int:
    """Collect the garbage, then move every object still tracked to the permanent generation;
    returns how many are frozen in all. After the first call a collection walks only what
    came since, so later calls (a model loaded) are quick."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
