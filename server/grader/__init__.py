"""Sandboxed grading of student code: a zygote forks one confined child per submission.

    grader = Grader(limits=Limits(), dev_mode=False)
    grader.start()                                   # never raises; see grader.status()
    with grader.session(code) as child:              # SandboxUnavailable if it cannot run
        value = child.call("aggregate", D_obs, D_act, new_obs, new_act)
        child.elapsed                                # Elapsed(cpu=..., wall=...) seconds
    grader.stop()

Modules: ``sandbox`` (the trusted parent: Grader, Session), ``zygote`` (the forking process),
``layers`` and ``seccomp`` (the child's confinement), ``child`` (the child's request loop),
``protocol`` (length-framed, size-capped JSON, numpy arrays' bytes in it as base64;
never pickle), ``frames`` (the frames over pipes), ``selftest`` (start-up probes),
``procview`` (the parent's /proc view of a child), ``limits`` (the frozen Limits dataclass: the
one owner of every limit, also rebuilt by the child from the same values).

Choices worth knowing:

* The child needs no file at all. Every module a submission may import is imported by the
  zygote before it forks; the child then sits in an empty read-only root with Landlock
  denying every file right. This is also how the Python under /root/.pyenv (mode 0700, not
  readable by nobody) is handled: nothing is read after the uid drop, so nothing needs
  granting. Importing anything else fails with "module 'x' is not available in the grader".
* The zygote is a fresh interpreter (``python -I``) with a minimal environment that loads only
  this package from its directory: the app, its settings, tokens, lab references and hidden
  tests are never in the memory the children copy.
* seccomp is a hand-assembled BPF allow-list (x86-64; no libseccomp needed). Other
  architectures are killed; on a non-x86-64 host the layer is missing and the grader refuses.
* ``Grader(warm_children=2)`` keeps two pristine, already confined children waiting for code,
  so fork + confinement (~5 ms) leave the critical path when the machine has slack. A child
  serves exactly one submission and is then killed; none is reused.
* As root, the zygote enters one empty net, ipc and UTS namespace and one mount namespace
  whose root is an empty read-only tmpfs, and all children share them (per child they cost
  ~2.5 ms of kernel CPU); seccomp and the children's lack of any capability there leave them
  no way to use a shared namespace to meet. The user namespace is per child.
* seccomp is laid out as a binary search over the call number: the kernel walks a filter for
  every call number when it installs it, a third of a millisecond per child for a list.
* The parent's own work is bounded too: a call's reply may be about as large as its request
  (``Limits.reply_bytes``), decoding counts values and containers as it goes and stops past
  ``reply_values`` / ``reply_containers``, the parent CPU spent decoding is charged to the
  submission (``Session.decode_seconds``), and a reply trickled a byte at a time is read with
  back-off rather than one system call per byte.
* Calls that name another process are allowed on oneself only; futexes are private only;
  sysinfo and capget are refused; each child has its own UTS namespace (host name "sandbox").
* Required layers (else refuse, unless dev_mode): closed fds, setsid, uid drop, rlimits,
  no_new_privs, Landlock, seccomp, single-threaded zygote. Namespaces and the empty root are
  defence in depth and may be absent (e.g. in a container); status() lists what is active.
"""

from .limits import Limits
from .outcomes import Elapsed, StudentCodeError
from .sandbox import Grader, SandboxUnavailable, Session

__all__ = ["Elapsed", "Grader", "Limits", "SandboxUnavailable", "Session", "StudentCodeError"]
