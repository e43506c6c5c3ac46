"""What every worker process of a pool (`armdata build`'s simulation, `armdata eval --workers N`) does first."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal


def init_worker() -> None:
    """A pool worker's initializer: Ctrl-C is left to the parent (which stops the pool), the worker dies with its
    parent even on kill -9, and the video encoder stays quiet."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is handled by the parent, which stops the pool
    with contextlib.suppress(Exception):  # Linux: die with the parent, even on kill -9
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    os.environ.setdefault("SVT_LOG", "1")
