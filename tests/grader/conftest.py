import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from server.grader import Grader, Limits  # noqa: E402


@pytest.fixture(scope="session")
def grader():
    g = Grader(limits=Limits(), dev_mode=False)
    g.start()
    assert g.available, g.status()
    yield g
    g.stop()
