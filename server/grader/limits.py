"""Per-submission limits, written as data (one frozen dataclass)."""

from __future__ import annotations

from dataclasses import dataclass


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
        """Largest reply frame the parent accepts before it kills the child."""
        return self.output_bytes + 4 * self.stdout_reply_bytes + 4 * self.message_chars + 4096
