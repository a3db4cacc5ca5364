"""Per-submission limits, written as data (one frozen dataclass)."""

from __future__ import annotations

from dataclasses import dataclass, fields


class CodeProblem(ValueError):
    """A submission refused before it runs; ``too_large`` says whether its size is why."""

    def __init__(self, message: str, too_large: bool = False):
        super().__init__(message)
        self.message = message
        self.too_large = too_large


@dataclass(frozen=True)
class Limits:
    """What one submission (one child, all its calls together) may use."""

    cpu_seconds: int = 2
    """CPU time for the whole session; RLIMIT_CPU with soft = hard, so the kernel sends SIGKILL."""
    wall_seconds: float = 5.0
    """Wall clock for the whole session, from fork to the last reply; enforced by the parent."""
    output_bytes: int = 1 << 20
    """Largest encoded return value of one call, and the most a submission may print in total."""
    code_bytes: int = 64 << 10
    """Largest submission source, UTF-8 encoded."""
    memory_bytes: int = 256 << 20
    """Address space the child may add on top of the zygote's VmSize (RLIMIT_AS is relative)."""
    open_files: int = 8
    """RLIMIT_NOFILE: the child holds fds 0-4 and can open nothing useful anyway."""
    stdout_reply_bytes: int = 64 << 10
    """How much of what the student printed is sent back with each reply (for feedback)."""
    message_chars: int = 2000
    """Longest student-facing error message."""
    reply_values: int = 1 << 16
    """Most numbers, strings and containers one reply may carry (array elements included):
    decoding is counted as it goes and stops past this, so a reply costs bounded parent work."""
    reply_containers: int = 1 << 10
    """Most lists, tuples and dicts one reply may carry (the labs return a few arrays, or at
    most a few hundred rows as lists)."""
    reply_min_bytes: int = 16 << 10
    """Every call may return at least this much; beyond it a call's reply is capped at
    ``reply_factor`` times the size of its request (see :meth:`reply_bytes`)."""
    reply_factor: int = 8
    decode_seconds: float = 0.5
    """Parent CPU time decoding one submission's replies may take, all calls together."""
    sandbox_uid: int = 65534
    """Unprivileged uid the child drops to when the zygote runs as root (nobody)."""
    sandbox_gid: int = 65534
    """Unprivileged gid (nogroup)."""

    def __post_init__(self) -> None:
        if int(self.cpu_seconds) != self.cpu_seconds or self.cpu_seconds < 1:
            raise ValueError("cpu_seconds must be a whole number >= 1 (RLIMIT_CPU has 1 s granularity)")
        if self.wall_seconds <= 0 or self.output_bytes <= 0 or self.code_bytes <= 0:
            raise ValueError("limits must be positive")
        if self.open_files < 5:
            raise ValueError("open_files must be >= 5 (the child holds fds 0-4)")

    @property
    def frame_bytes(self) -> int:
        """Largest reply frame the parent accepts before it kills the child (any call)."""
        return self.output_bytes + self.frame_overhead

    @property
    def frame_overhead(self) -> int:
        """What a reply frame may hold besides the value: printed text, a message, framing."""
        return 4 * self.stdout_reply_bytes + 4 * self.message_chars + 4096

    def reply_bytes(self, request_bytes: int) -> int:
        """Largest encoded return value of one call whose request was ``request_bytes`` long:
        a lab's functions return about as much as they are given, so a call on a small input
        cannot make the parent read and decode a megabyte."""
        return min(self.output_bytes, max(self.reply_min_bytes, self.reply_factor * request_bytes))

    def check_code(self, code: object) -> None:
        """The one check of a submission's source: raises :class:`CodeProblem` if it cannot
        be graded at all (not text, not UTF-8, over ``code_bytes``, a NUL)."""
        if not isinstance(code, str):
            raise CodeProblem("the code must be text.")
        try:
            size = len(code.encode("utf-8"))
        except UnicodeEncodeError:
            raise CodeProblem("the code is not valid UTF-8 text (it holds a lone surrogate); "
                              "save it as UTF-8 and submit again.") from None
        if size > self.code_bytes:
            raise CodeProblem(f"the code is {size} bytes; the limit for a submission is "
                              f"{self.code_bytes // 1024} KiB. Submit just the functions the "
                              f"lab asks for.", too_large=True)
        if "\x00" in code:
            raise CodeProblem("the code contains a NUL character.")

    def code_problem(self, code: object) -> str | None:
        """Why this submission cannot be graded at all (see :meth:`check_code`), or None."""
        try:
            self.check_code(code)
        except CodeProblem as e:
            return e.message
        return None

    @classmethod
    def from_dict(cls, data: dict) -> "Limits":
        """The Limits a child rebuilds from the JSON the zygote was started with."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})
