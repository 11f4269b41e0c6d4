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

__all__ = ["process_pool", "die_with_parent", "usable_cores"]


def die_with_parent(parent: int) -> None:
    """Ask Linux to kill this process the moment its parent ``parent`` dies (a no-op elsewhere)."""
    if sys.platform != "linux":
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the request was in place
        os._exit(1)


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _start_worker(parent: int, threads: int | None) -> None:
    die_with_parent(parent)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def process_pool(workers: int, threads: int | None = None) -> cf.ProcessPoolExecutor:
    """A spawn-context process pool whose workers die with this process.

    ``threads``: torch's intra-op threads in each worker (None: torch's default, every core, so
    that ``workers`` processes run ``workers`` times as many threads as there are cores)."""
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    return cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_start_worker,
                                  initargs=(os.getpid(), threads))
