"""The same bits on every machine: pinned BLAS kernels and one BLAS thread (twin.reproducible)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from twin.reproducible import NUMPY_AVX512, OPENBLAS_CORETYPE, cpu_flags, kernel_environment

X86 = frozenset({"sse2", "avx", "avx2", "fma"})

# a least-squares solve, a gradient and singular values of a 20000 x 120 system: the reductions
# that OpenBLAS splits across threads and whose kernels differ between CPUs
HASH = textwrap.dedent("""
    import hashlib, sys
    import numpy as np
    from twin.reproducible import one_blas_thread
    rng = np.random.default_rng(0)
    J, r = rng.standard_normal((20000, 120)), rng.standard_normal(20000)
    with one_blas_thread():
        x = np.linalg.lstsq(J, r, rcond=None)[0]
        g, s = J.T @ (J @ x - r), np.linalg.svd(J, compute_uv=False)
    print(hashlib.sha1(x.tobytes() + g.tobytes() + s.tobytes()).hexdigest())
""")


def _run(code: str, **env: str) -> str:
    full = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS")}
    full.update(env)
    out = subprocess.run([sys.executable, "-c", code], env=full, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_an_x86_cpu_with_avx2_gets_the_haswell_blas_and_numpy_without_avx512():
    env = kernel_environment({}, machine="x86_64", cpu_flags=X86 | {"avx512f"}, numpy_version="2.4.6")
    assert env == {"OPENBLAS_CORETYPE": OPENBLAS_CORETYPE, "NPY_DISABLE_CPU_FEATURES": NUMPY_AVX512}


def test_what_the_user_set_is_kept_and_other_machines_get_nothing():
    assert kernel_environment({"OPENBLAS_CORETYPE": "Zen"}, machine="x86_64", cpu_flags=X86,
                              numpy_version="2.4.0") == {"NPY_DISABLE_CPU_FEATURES": NUMPY_AVX512}  # fmt: skip
    assert kernel_environment({}, machine="aarch64", cpu_flags=frozenset({"asimd"}), numpy_version="2.4.0") == {}
    assert kernel_environment({}, machine="x86_64", cpu_flags=frozenset({"sse2", "avx"}), numpy_version="2.4.0") == {}
    # numpy before 2.4 names its targets otherwise: only the BLAS is pinned
    assert kernel_environment({}, machine="AMD64", cpu_flags=X86, numpy_version="1.26.4") == {
        "OPENBLAS_CORETYPE": OPENBLAS_CORETYPE}


def test_one_blas_thread_gives_the_same_bits_whatever_openblas_num_threads_says():
    one, two = _run(HASH, OPENBLAS_NUM_THREADS="1"), _run(HASH, OPENBLAS_NUM_THREADS="2")
    assert len(one) == 40 and one == two


@pytest.mark.skipif(not {"avx2", "fma"} <= cpu_flags(), reason="pins kernels only on x86-64 with AVX2 and FMA")
def test_the_command_line_loads_the_pinned_blas_kernels():
    code = textwrap.dedent("""
        from twin.reproducible import pin_kernels
        pin_kernels()
        import numpy, scipy.linalg
        from threadpoolctl import threadpool_info
        print(sorted({i["architecture"] for i in threadpool_info() if i["internal_api"] == "openblas"}))
    """)
    assert _run(code) == f"['{OPENBLAS_CORETYPE}']"


@pytest.mark.skipif(not {"avx2", "fma"} <= cpu_flags(), reason="pins kernels only on x86-64 with AVX2 and FMA")
def test_a_fit_started_from_a_script_without_pinned_kernels_warns_once():
    code = textwrap.dedent("""
        import numpy  # before pin_kernels: too late to pin
        from twin.reproducible import on_one_blas_thread, pin_kernels
        assert pin_kernels() == {}
        fit = on_one_blas_thread(lambda: 1.0)
        fit(), fit()
    """)
    stripped = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")}
    out = subprocess.run([sys.executable, "-c", code], env=stripped, capture_output=True, text=True, check=True)
    assert out.stderr.count("UnpinnedKernelsWarning") == 1, out.stderr
    assert "OPENBLAS_CORETYPE" in out.stderr and "pin_kernels()" in out.stderr
    pinned = {**stripped, **kernel_environment({}, machine="x86_64", cpu_flags=cpu_flags(), numpy_version="2.4")}
    out = subprocess.run([sys.executable, "-c", code], env=pinned, capture_output=True, text=True, check=True)
    assert "Warning" not in out.stderr, out.stderr
