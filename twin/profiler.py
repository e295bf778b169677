"""MuJoCo's built-in profiler, which the Python bindings switch on and this project switches off.

MuJoCo times each stage of ``mj_step`` into ``mjData.timer`` only while the timer callback
``mjcb_time`` is installed; in C it is NULL by default ("most of the time the user does not need
timing, and in that case there is no reason to call timing functions", MuJoCo's *Simulation*
chapter). The Python bindings install a native clock in it on import, and ``set_mjcb_time(None)``
restores that clock rather than NULL. For this 2-DoF model the clock is a third of a physics step
(RK4 at 2.5 ms: 8.4 against 5.1 us a step, ``scripts/bench_twin.py`` prints both), and the
identification and the diagnosis are simulation-bound. No code here reads ``mjData.timer``.

Switching the profiler off changes no simulated number: the callback only feeds the timers.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

import mujoco

_LIBRARY_PATTERNS = ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll")


def _time_callback() -> ctypes.c_void_p | None:
    """The ``mjcb_time`` pointer inside the libmujoco the bindings loaded, or None if not found."""
    folder = Path(mujoco.__file__).parent
    mode = getattr(os, "RTLD_NOLOAD", 0) | ctypes.DEFAULT_MODE
    for pattern in _LIBRARY_PATTERNS:
        for path in sorted(folder.glob(pattern)):
            try:
                library = ctypes.CDLL(str(path), mode=mode)
                return ctypes.c_void_p.in_dll(library, "mjcb_time")
            except (OSError, ValueError):
                continue
    return None


def profiler_enabled() -> bool | None:
    """Whether MuJoCo's timer callback is installed; None if the library could not be inspected."""
    callback = _time_callback()
    return None if callback is None else callback.value is not None


def disable_profiler() -> bool:
    """Set ``mjcb_time`` to NULL for this process (every thread); returns whether it is now off.

    ``mjData.timer`` durations then read zero, as in C MuJoCo by default. A Python callable installed later
    with ``mujoco.set_mjcb_time`` switches the profiler back on.
    """
    callback = _time_callback()
    if callback is None:
        return False
    callback.value = None
    return True


def enable_profiler() -> None:
    """Put back the bindings' own clock (what ``mujoco.set_mjcb_time(None)`` installs)."""
    mujoco.set_mjcb_time(None)
