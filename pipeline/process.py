"""What every s2 process that runs torch sets before torch starts, and the cores it may use.

OpenMP reads its settings once, when torch loads it, so they are made first thing in every stage
script and in `s2` (`prepare_process`), and passed to each Ray actor's environment
(`openmp_env`). The wait policy is libgomp's own (spin a while, then sleep), chosen by
measurement (docs/DESIGN.md, "Threads"): passive waiting cost 50% at 2 threads on a quiet
machine, and under load the thread rules keep torch off the case where spinning hurts. A value
the user set in the environment wins. This module imports nothing of the project, so a stage
script's code deps do not grow by importing it first.
"""

from __future__ import annotations

import os

# OpenMP's settings for a process that runs torch; the environment's own values win.
OPENMP_DEFAULTS: dict[str, str] = {}


def openmp_env() -> dict[str, str]:
    """OpenMP's settings for a process that runs torch (this one, a Ray actor): the project's
    defaults, each replaced by the environment's own value where it has one."""
    return {key: os.environ.get(key, value) for key, value in OPENMP_DEFAULTS.items()}


def prepare_process() -> None:
    """Set OpenMP's wait policy before torch starts (it reads the environment once)."""
    os.environ.update(openmp_env())


def cores() -> int:
    """The cores this process may run on (its affinity, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)
