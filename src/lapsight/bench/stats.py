"""Summary statistics of timings, shared by every benchmark."""

from __future__ import annotations

import platform
from collections.abc import Sequence

import numpy as np


def summarise(values: Sequence[float] | np.ndarray, unit: str = "ms") -> dict[str, float]:
    """Median, p95, p99, max, mean and count of a list of values, keys suffixed by ``unit``."""
    a = np.asarray(values, np.float64)
    return {
        f"median_{unit}": float(np.median(a)),
        f"p95_{unit}": float(np.percentile(a, 95)),
        f"p99_{unit}": float(np.percentile(a, 99)),
        f"max_{unit}": float(a.max()),
        f"mean_{unit}": float(a.mean()),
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
