"""Child processes that cannot outlive their parent: every spawner of the project (the
launcher, the router, ``lcdm reproduce``, the tests) starts its children with ``spawn`` or
``run``, so a SIGKILLed ``lcdm up`` or pytest leaves no router, DSO, agent or recorder behind.

Linux's ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, set in the child between fork and exec, makes the
kernel SIGKILL the child when the *thread* that forked it ends: spawn from a thread that lives
as long as the child (the main thread, or the thread that waits for it). The setting survives
exec (``python -m ...``, also through ``ip netns exec``, which execs its command in the same
process) unless the program exec'd is set-user-ID or has file capabilities. A child whose
parent ended before the setting took hold kills itself. The signal is SIGKILL, not SIGTERM: a
process stopped by a SIGSTOP fault, or inside a long solver call, still ends at once.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
from collections.abc import Callable, Sequence
from typing import Any

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up here, not in the forked child
_prctl.argtypes = [ctypes.c_int, ctypes.c_ulong]
_prctl.restype = ctypes.c_int


def die_with(parent: int) -> None:
    """In a forked child: SIGKILL me when ``parent``'s forking thread ends (at once if it
    already has)."""
    if _prctl(PR_SET_PDEATHSIG, signal.SIGKILL) != 0 or os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGKILL)


def _dies_with(parent: int) -> Callable[[], None]:
    """The child's pre-exec step: ``die_with(parent)``."""
    return lambda: die_with(parent)


def spawn(argv: Sequence[str], **popen: Any) -> subprocess.Popen:
    """``subprocess.Popen(argv, **popen)`` whose child is SIGKILLed when this thread ends."""
    return subprocess.Popen(argv, preexec_fn=_dies_with(os.getpid()), **popen)


def run(argv: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess:
    """``subprocess.run(argv, **kwargs)`` whose child is SIGKILLed when this thread ends."""
    return subprocess.run(argv, preexec_fn=_dies_with(os.getpid()), **kwargs)
