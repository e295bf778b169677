"""The same floating-point results on every machine: pinned BLAS kernels and one BLAS thread.

A fit's path can pass close to a decision (which candidate a score test ranks first, whether a
trial step is accepted), and there the last bits of a sum decide. Three things change those bits
between machines that run the same code on the same data:

- **BLAS threads.** OpenBLAS splits some reductions (dot products, matrix-vector products) across
  its threads; another split rounds differently. :func:`one_blas_thread` runs a block with one
  BLAS thread, whatever ``OPENBLAS_NUM_THREADS`` says. The matrices here are small (a Jacobian of
  some 10^4 rows by 10^2 columns) and the time is in MuJoCo's rollouts, which have their own
  threads, so this costs little (``scripts/bench_identify.py``).
- **BLAS kernels.** OpenBLAS picks its kernels for the CPU at load time (Haswell kernels on an AMD
  EPYC, SkylakeX's AVX-512 kernels on a Xeon); they accumulate in different orders.
  ``OPENBLAS_CORETYPE`` fixes the choice before the library loads.
- **numpy's SIMD loops.** numpy dispatches some ufuncs to AVX-512 code where the CPU has it; its
  ``NPY_DISABLE_CPU_FEATURES`` keeps the AVX2 code paths.

:func:`kernel_environment` says which variables to set; :func:`pin_kernels` sets them and must run
before numpy is imported (the ``rotpend`` command does this first; the worker processes it spawns
inherit the environment). A variable the user set is left as it is. MuJoCo's own code is compiled
for one instruction set and needs none of this.

The library cannot pin kernels once numpy is loaded: its fitting entry points
(:func:`on_one_blas_thread`) warn with :class:`UnpinnedKernelsWarning`, once per process, when a
script or notebook imported numpy without :func:`pin_kernels`.
"""

from __future__ import annotations

import functools
import os
import platform
import sys
import warnings
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from importlib import metadata
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")

OPENBLAS_CORETYPE = "Haswell"
"""AVX2 + FMA kernels: the widest that every x86-64 machine this runs on has (AMD since Zen, Intel
since Haswell, both with and without AVX-512)."""

NUMPY_AVX512 = "X86_V4 AVX512_ICL AVX512_SPR"
"""numpy's (>= 2.4) dispatch targets above AVX2 on x86-64; disabling one the CPU lacks is allowed."""


def kernel_environment(
    environ: Mapping[str, str], *, machine: str, cpu_flags: frozenset[str], numpy_version: str | None
) -> dict[str, str]:
    """The environment variables to set (name -> value) so that OpenBLAS and numpy use the same
    kernels on every x86-64 CPU with AVX2 and FMA: none elsewhere, and none the user already set."""
    if machine.lower() not in ("x86_64", "amd64") or not {"avx2", "fma"} <= cpu_flags:
        return {}
    out = {"OPENBLAS_CORETYPE": OPENBLAS_CORETYPE}
    if numpy_version is not None and _at_least(numpy_version, (2, 4)):
        out["NPY_DISABLE_CPU_FEATURES"] = NUMPY_AVX512
    return {k: v for k, v in out.items() if k not in environ}


def _at_least(version: str, minimum: tuple[int, int]) -> bool:
    parts = []
    for piece in version.split(".")[:2]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts) >= minimum


def cpu_flags(path: str = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags as Linux lists them (empty where there is no such file)."""
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def pin_kernels() -> dict[str, str]:
    """Set :func:`kernel_environment`'s variables in this process (before numpy loads) and return
    them; nothing once numpy or scipy is imported, when it would no longer take effect."""
    if "numpy" in sys.modules or "scipy" in sys.modules:
        return {}
    env = unpinned_kernels()
    os.environ.update(env)
    return env


def unpinned_kernels() -> dict[str, str]:
    """The variables :func:`pin_kernels` would set that this process runs without (name -> value):
    empty under the ``rotpend`` command, after :func:`pin_kernels` ran in time, where the user set
    them, and on machines that need none."""
    try:
        numpy_version: str | None = metadata.version("numpy")
    except metadata.PackageNotFoundError:
        numpy_version = None
    return kernel_environment(os.environ, machine=platform.machine(), cpu_flags=cpu_flags(),
                              numpy_version=numpy_version)  # fmt: skip


class UnpinnedKernelsWarning(UserWarning):
    """A fit runs on this CPU's own BLAS or numpy kernels, not the ones the ``rotpend`` command pins."""


def warn_if_unpinned() -> None:
    """Warn (:class:`UnpinnedKernelsWarning`; Python shows it once per process) when this process
    runs without some of :func:`pin_kernels`'s variables."""
    missing = unpinned_kernels()
    if missing:
        names = ", ".join(sorted(missing))
        warnings.warn(f"{names} unset when numpy loaded: a fit can take another path on this CPU than under the "
                      "rotpend command; call twin.reproducible.pin_kernels() before importing numpy",
                      UnpinnedKernelsWarning, stacklevel=1)  # fmt: skip


def one_blas_thread() -> AbstractContextManager:
    """A block in which every loaded BLAS (numpy's and scipy's) runs on one thread."""
    import numpy  # noqa: F401  (loads numpy's BLAS so that the limit reaches it)
    import scipy.linalg  # noqa: F401  (scipy's)
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def on_one_blas_thread(fn: Callable[..., R]) -> Callable[..., R]:
    """Decorator: ``fn`` runs under :func:`one_blas_thread` (the library's entry points that fit),
    after :func:`warn_if_unpinned`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs) -> R:
        with one_blas_thread():  # loads numpy and scipy first, whose imports reset warnings' registry
            warn_if_unpinned()
            return fn(*args, **kwargs)

    return wrapper


class OnOneBlasThread(Generic[T, R]):
    """``fn`` run under :func:`one_blas_thread` (picklable when ``fn`` is: an executor's task)."""

    def __init__(self, fn: Callable[[T], R]) -> None:
        self.fn = fn

    def __call__(self, task: T) -> R:
        with one_blas_thread():
            return self.fn(task)
