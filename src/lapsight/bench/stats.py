"""Summary statistics of timings, shared by every benchmark."""

from __future__ import annotations

import platform
from collections.abc import Sequence

import numpy as np


def summarise(ms: Sequence[float]) -> dict[str, float]:
    """Median, p95, p99, mean and count of a list of milliseconds."""
    a = np.asarray(ms, np.float64)
    return {
        "median_ms": float(np.median(a)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "n": int(a.size),
    }


def machine() -> dict[str, object]:
    """What the numbers were measured on."""
    import os

    import cv2

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "opencv_threads": cv2.getNumThreads(),
    }
