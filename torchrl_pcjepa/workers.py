"""Worker processes that end with the process that started them.

MuJoCo's ray casting holds the GIL, so collection, re-sensing and evaluation run in processes. A
worker of a killed ``pcjepa collect`` would otherwise go on casting until its episode is done and
only then notice that no one reads its result.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import signal
import sys

__all__ = ["process_pool", "die_with_parent"]


def die_with_parent(parent: int) -> None:
    """Ask Linux to kill this process the moment its parent ``parent`` dies (a no-op elsewhere)."""
    if sys.platform != "linux":
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the request was in place
        os._exit(1)


def process_pool(workers: int) -> cf.ProcessPoolExecutor:
    """A spawn-context process pool whose workers die with this process."""
    return cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=die_with_parent,
                                  initargs=(os.getpid(),))
