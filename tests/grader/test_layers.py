"""Fail closed: a grader whose children lack a required layer refuses to grade; optional
layers (namespaces, the empty root) may be missing, as in a container, and the attacks are
still contained. Layers are knocked out with a test-only switch."""

import os
import socket

import pytest

from server.grader import Grader, Limits, SandboxUnavailable

from .helpers import error_of, run


@pytest.mark.parametrize("layer", ["landlock", "seccomp", "rlimits", "uid", "fds", "no_new_privs"])
def test_refuses_to_grade_without_a_required_layer(layer):
    g = Grader(_test_skip_layers=(layer,))
    g.start()
    try:
        status = g.status()
        assert status["available"] is False
        assert layer in status["reason"] or "start-up failed" in status["reason"]
        with pytest.raises(SandboxUnavailable):
            g.session("def f():\n    return 1\n")
    finally:
        g.stop()


def test_dev_mode_grades_without_seccomp_but_says_so(caplog):
    g = Grader(dev_mode=True, _test_skip_layers=("seccomp",))
    g.start()
    try:
        status = g.status()
        assert status["available"] and status["dev_mode"] and status["layers"]["seccomp"] is False
        assert "seccomp" in status["reason"]
        assert any("DEV MODE" in r.getMessage() for r in caplog.records)
        assert run(g, "def f():\n    return 5\n") == 5
    finally:
        g.stop()


@pytest.fixture(scope="module")
def container_like():
    """No namespaces at all: the empty root falls back to chroot."""
    g = Grader(limits=Limits(cpu_seconds=1, wall_seconds=1.0),
               _test_skip_layers=("netns", "mntns", "ipcns", "userns"))
    g.start()
    yield g
    g.stop()


def test_without_namespaces_the_grader_still_runs(container_like):
    status = container_like.status()
    assert status["available"], status
    assert status["layers"]["fsroot"] and not status["layers"]["netns"]


def test_without_namespaces_cannot_connect_to_loopback(container_like):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(0.3)
    port = srv.getsockname()[1]
    try:
        error_of(container_like, f"import socket\ndef f():\n    socket.create_connection(('127.0.0.1', {port}))\n")
        with pytest.raises(socket.timeout):
            srv.accept()
    finally:
        srv.close()


def test_without_namespaces_cannot_read_or_write_files(container_like, tmp_path):
    secret = tmp_path / "reference.py"
    secret.write_text("SECRET = 1\n")
    os.chmod(tmp_path, 0o755)
    for src in (f"open({str(secret)!r}).read()", "open('/etc/passwd').read()", "__import__('os').listdir('/tmp')",
                f"open({str(tmp_path / 'new')!r}, 'w')"):
        error_of(container_like, f"def f():\n    return {src}\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reference.py"]


def test_without_namespaces_cannot_kill_or_fork(container_like):
    for src in ("import os\ndef f():\n    os.kill(-1, 9)\n", "import os\ndef f():\n    os.fork()\n"):
        e = error_of(container_like, src)
        assert e.kind == "exception" and "PermissionError" in e.message


def test_without_namespaces_infinite_loop_still_ends(container_like):
    assert error_of(container_like, "def f():\n    while True:\n        pass\n").kind == "timeout"


@pytest.fixture(scope="module")
def unprivileged():
    """A zygote that is not root (as on a developer's machine): user namespace first."""
    g = Grader(limits=Limits(cpu_seconds=1, wall_seconds=1.0), _test_zygote_uid=65534)
    g.start()
    yield g
    g.stop()


def test_unprivileged_grader_has_every_layer(unprivileged):
    status = unprivileged.status()
    assert status["available"], status
    assert all(status["layers"].values()), status["layers"]


def test_unprivileged_cannot_read_write_connect_or_kill(unprivileged, tmp_path):
    secret = tmp_path / "tests.py"
    secret.write_text("EXPECTED = 42\n")
    os.chmod(tmp_path, 0o777)
    for src in (f"open({str(secret)!r}).read()", f"open({str(tmp_path / 'new')!r}, 'w')",
                "__import__('socket').create_connection(('127.0.0.1', 22))", "__import__('os').kill(-1, 9)",
                "__import__('os').fork()"):
        e = error_of(unprivileged, f"def f():\n    return {src}\n")
        assert e.kind == "exception", (src, e)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tests.py"]
