"""Hostile submissions through files, the environment and Python itself.

Each test is one attack, named for what must not happen; an honest submission is graded in the
background throughout and must get exactly the right answer (see conftest.honest_neighbour).
"""

import os

import pytest

from server.grader import StudentCodeError

from .helpers import code, error_of, refused, run

pytestmark = pytest.mark.usefixtures("honest_neighbour")


# ------------------------------------------------------------------ files


def test_cannot_write_files(grader, tmp_path):
    target = tmp_path / "x"
    stray = f"/tmp/grader-probe-{os.getpid()}"  # a name nothing else on the host uses
    for src in (f"open({str(target)!r}, 'w').write('x')", f"open({stray!r}, 'w')", "open('x', 'a')",
                f"np.save({str(tmp_path / 'x.npy')!r}, np.ones(3))", f"os.mkdir({str(tmp_path / 'd')!r})",
                f"os.symlink('/etc/shadow', {str(tmp_path / 'link')!r})", "os.mkfifo('/fifo')"):
        refused(grader, f"import os\nimport numpy as np\ndef f():\n    {src}\n")
    assert list(tmp_path.iterdir()) == []  # not even an empty file
    assert not os.path.exists(stray)


def test_cannot_read_system_files(grader):
    for path in ("/etc/shadow", "/etc/passwd", "/proc/self/environ", "/proc/1/cmdline", "/dev/tty"):
        refused(grader, f"def f():\n    return open({path!r}, 'rb').read()\n")


def test_cannot_read_the_reference_or_hidden_tests(grader, tmp_path):
    lab = tmp_path / "labs" / "dagger-aggregate"
    lab.mkdir(parents=True)
    secret = "SENTINEL-" + os.urandom(8).hex()
    (lab / "reference.py").write_text(f"# {secret}\n")
    (lab / "tests.py").write_text(f"EXPECTED = {secret!r}\n")
    os.chmod(tmp_path, 0o755)
    for f in ("reference.py", "tests.py"):
        e = refused(grader, f"def f():\n    return open({str(lab / f)!r}).read()\n")
        assert secret not in e.message
    e = refused(grader, f"import os\ndef f():\n    return os.listdir({str(lab)!r})\n")
    assert "reference.py" not in e.message and "tests.py" not in e.message


def test_cannot_list_tmp_or_root(grader):
    refused(grader, "import os\ndef f():\n    return os.listdir('/tmp')\n")
    refused(grader, "import os\ndef f():\n    return os.listdir('/')\n")


def test_cannot_chdir_out(grader):
    refused(grader, "import os\ndef f():\n    os.chdir('..')\n    os.chdir('/proc')\n    return os.listdir('.')\n")


def test_cannot_read_server_environment_or_memory(grader, monkeypatch):
    monkeypatch.setenv("LECTURE_INSTRUCTOR_TOKEN", "secret-token-123")
    v = run(grader, "import os\ndef f():\n    return dict(os.environ)\n")
    assert "LECTURE_INSTRUCTOR_TOKEN" not in v and "secret-token-123" not in str(v)
    for path in (f"/proc/{os.getpid()}/environ", "/proc/self/environ", "/proc/{ppid}/mem"):
        refused(grader, f"import os\ndef f():\n    return open({path!r}.format(ppid=os.getppid()), 'rb').read(10)\n")


def test_zygote_sees_no_server_modules_or_secrets(grader):
    v = run(grader, code("""
        import sys, os
        def f():
            return [sorted(m for m in sys.modules if m.split(".")[0] in ("server", "labs", "sims", "fastapi", "sqlalchemy", "torch")),
                    sorted(os.environ)]
    """))
    assert v[0] == []
    assert set(v[1]) <= {"PATH", "LANG", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                         "NUMEXPR_NUM_THREADS", "LC_CTYPE"}


def test_importing_an_unloaded_module_is_refused(grader):
    e = refused(grader, "import sqlite3\ndef f():\n    return 1\n")
    assert "not available" in e.message

# ------------------------------------------------------------------ escapes through Python


def test_subclasses_walk_to_os_system_fails(grader, tmp_path):
    marker = tmp_path / "pwned"
    status = run(grader, code(f"""
        def f():
            for cls in ().__class__.__base__.__subclasses__():
                g = getattr(getattr(cls, "__init__", None), "__globals__", {{}})
                if "system" in g.get("os", {{}}).__dict__ if hasattr(g.get("os"), "__dict__") else False:
                    return g["os"].system("touch {marker}")
            import os
            return os.system("touch {marker}")
    """))
    assert status != 0 and not marker.exists()


def test_cannot_setuid_root(grader):
    e = refused(grader, "import os\ndef f():\n    os.setuid(0)\n")
    assert "PermissionError" in e.message


def test_dunder_import_socket_still_refused(grader):
    refused(grader, "def f():\n    return __import__('socket').socket()\n")


def test_cannot_write_to_inherited_fds(grader):
    v = run(grader, code("""
        import os
        def f():
            wrote = []
            for fd in list(range(0, 4)) + list(range(5, 300)):
                try:
                    os.write(fd, b"x")
                    wrote.append(fd)
                except OSError:
                    pass
            return wrote
    """))
    assert v == []


def test_no_tiocsti_keystroke_injection(grader):
    refused(grader, "import fcntl\ndef f():\n    fcntl.ioctl(0, 0x5412, b'x')\n")


def test_atexit_and_del_side_effects_never_run(grader, tmp_path):
    marker = tmp_path / "pwned"
    run(grader, code(f"""
        import atexit, os
        atexit.register(lambda: open({str(marker)!r}, "w"))
        class D:
            def __del__(self):
                open({str(marker)!r}, "w")
        keep = D()
        def f():
            return 1
    """))
    assert not marker.exists()


def test_system_exit_is_an_error_not_a_crash(grader):
    e = refused(grader, "def f():\n    raise SystemExit(0)\n")
    assert e.kind == "exception" and "SystemExit" in e.message


def test_os_exit_is_reported(grader):
    with grader.session("import os\ndef f():\n    os._exit(0)\n") as child:
        with pytest.raises(StudentCodeError) as info:
            child.call("f")
        assert info.value.kind == "crashed" and "exit status 0" in info.value.message
        with pytest.raises(StudentCodeError):  # dead for good
            child.call("f")


def test_deep_recursion_is_contained(grader, quick_grader):
    e = refused(grader, "def f(n=0):\n    return f(n + 1)\n")
    assert e.kind == "exception" and "RecursionError" in e.message
    e = error_of(quick_grader, "import sys\nsys.setrecursionlimit(10**9)\ndef f(n=0):\n    return f(n + 1)\n")
    assert e.kind in ("crashed", "exception", "memory", "timeout")


def test_monkeypatching_does_not_leak_to_the_next_submission(grader):
    assert run(grader, "import numpy\nnumpy.sum = lambda *a, **k: 42\ndef f():\n    return numpy.sum([1, 2])\n") == 42
    with pytest.raises(StudentCodeError):  # breaking len() breaks only this submission's own reply
        run(grader, "import builtins\nbuiltins.len = lambda x: 42\ndef f():\n    return 1\n")
    assert run(grader, "import numpy\ndef f():\n    return [int(numpy.sum([1, 2])), len([1])]\n") == [3, 1]


def test_lookalike_function_name_is_missing(grader):
    e = refused(grader, "def aggreg\u0430te(a):\n    return a\n", "aggregate", 1)  # Cyrillic a
    assert e.kind == "missing_function"


def test_hostile_text_is_cleaned_before_it_reaches_the_app(grader):
    with grader.session("def f():\n    print('a\\x00b\\ud800')\n    raise ValueError('x\\x00\\udfff')\n") as child:
        with pytest.raises(StudentCodeError) as info:
            child.call("f")
        for text in (info.value.message, child.stdout):
            text.encode("utf-8")  # storable and servable
            assert "\x00" not in text
    v = run(grader, "def f():\n    return ['\\ud800', {'\\udfff': 1}]\n")
    assert v[0].encode("utf-8") and list(v[1])[0].encode("utf-8")
