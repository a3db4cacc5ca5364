"""The zygote's control channel: the fixed-size messages exchanged for every fork.

SOCK_SEQPACKET, one message per packet. The two messages of every fork are structs rather
than JSON, because every page the zygote writes between two forks is a copy-on-write fault
while a child lives (~6 µs each here) and JSON's coders are many pages of Python; the rare
messages (the zygote's start-up report, a failed fork) stay JSON objects.
"""

from __future__ import annotations

import struct

#: parent -> zygote: fork a child for this request id
FORK = struct.Struct("<Q")
#: zygote -> parent: b"F", request id, child pid; SCM_RIGHTS carries the child's pidfd, its
#: request pipe's write end and its result pipe's read end (THREE_FDS)
FORKED = struct.Struct("<cQi")
THREE_FDS = struct.Struct("<3i")
#: zygote -> parent: b"X", pid, wait4 status, CPU seconds (rusage), minor page faults
EXITED = struct.Struct("<ciidq")
