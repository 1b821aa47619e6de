"""A description of the machine a benchmark ran on, stored beside every figure."""

from __future__ import annotations

import os
import platform


def describe() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numpy
    import trimesh

    try:
        import embreex

        embree = getattr(embreex, "__version__", "installed")
    except ImportError:
        embree = "missing"
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "trimesh": trimesh.__version__,
        "embreex": embree,
        "platform": platform.platform(),
    }


def pin_to_one_core() -> int:
    """Pin this process (and threads it starts later) to one core; returns the core."""
    core = sorted(os.sched_getaffinity(0))[0]
    os.sched_setaffinity(0, {core})
    return core
