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


@pytest.fixture(scope="session")
def quick_grader():
    """Short limits, for the cases that must run into the CPU or wall clock."""
    g = Grader(limits=Limits(cpu_seconds=1, wall_seconds=1.0), dev_mode=False)
    g.start()
    assert g.available, g.status()
    yield g
    g.stop()


@pytest.fixture
def honest_neighbour(grader):
    """Grades honest submissions in the background during a hostile test; all must be right."""
    from .helpers import HonestNeighbour, honest_ok

    with HonestNeighbour(grader) as n:
        yield n
    assert grader.available and honest_ok(grader)
