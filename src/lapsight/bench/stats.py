"""What every benchmark records of the machine it ran on (the timings' summary is
:class:`lapsight.bench.results.Summary`)."""

from __future__ import annotations

import platform

import numpy as np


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
