"""A served process keeps its long-lived heap out of the garbage collector's walk
(``server.heap``): a full collection otherwise stalls every session ≈ 150 ms on the target."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from conftest import MODELS_DIR

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent('''
    import gc, json, sys, time
    from pathlib import Path
    from fastapi.testclient import TestClient
    from server.app import create_app
    from server.settings import Settings
    settings = Settings(data_dir=Path(sys.argv[1]), models_dir=Path(sys.argv[2]),
                        train_on_startup=False, start_grader=False, viser=False,
                        freeze_heap=sys.argv[3] == "on")
    out = {}
    with TestClient(create_app(settings)) as c:
        out["started"] = gc.get_freeze_count()
        with c.websocket_connect("/ws/sims/road") as ws:   # loads road's models
            ws.receive_json()
        out["loaded"] = gc.get_freeze_count()
        t = time.perf_counter(); gc.collect(); out["full_collection_s"] = time.perf_counter() - t
    print(json.dumps(out))
''')


def run(tmp_path: Path, mode: str) -> dict:
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / mode), str(MODELS_DIR),
                           mode], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_served_app_freezes_its_start_up_heap_and_each_loaded_model(tmp_path):
    on, off = run(tmp_path, "on"), run(tmp_path, "off")
    assert off["started"] == off["loaded"] == 0          # a test's app frees what it made
    assert on["started"] > 100_000                       # torch, numpy, the app: out of the walk
    assert on["loaded"] > on["started"]                  # and the models loaded later
    # a full collection then walks only what is not frozen
    assert on["full_collection_s"] < off["full_collection_s"]
