"""Child processes that do not outlive their parent.

A process pool's workers (``bidex datagen --workers``, ``bidex trials --workers``) and the
launcher's node processes keep running when their parent is killed (SIGTERM, SIGKILL, a closed
terminal): a killed ``bidex datagen`` left two workers holding both cores until their shard
was done. :func:`die_with_parent` asks the Linux kernel to send SIGTERM to the calling process
when its parent thread exits (``prctl(PR_SET_PDEATHSIG)``); pass it as a pool ``initializer``
(or call it first in one) or as ``subprocess.Popen(preexec_fn=...)``. Elsewhere it does
nothing.
"""

from __future__ import annotations

import ctypes
import os
import signal

PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int | None = None) -> bool:
    """SIGTERM this process when its parent dies; True if the kernel took the request.

    With ``parent_pid`` (the pid the parent had when it started the child) a parent that is
    already gone by the time the child gets here is caught too: the child then exits at once.
    """
    try:
        ok = ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG,
                                                            signal.SIGTERM) == 0  # fmt: skip
    except (OSError, AttributeError):
        return False
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)
    return ok
