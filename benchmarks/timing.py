"""The one timer every benchmark uses: the median wall time of repeated calls (the machine is noisy)."""

import time

import numpy as np


def median_seconds(fn, repeats: int) -> float:
    """Median seconds of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))
