"""The BLAS thread count of the running process, without threadpoolctl: a worker process that
shares the cores with others wants one thread (two OpenBLAS threads per process on a 2-core
machine make every product wait for the other process's)."""
from __future__ import annotations

import ctypes

__all__ = ["set_threads"]

_SETTERS = ("openblas_set_num_threads64_", "scipy_openblas_set_num_threads64_",
            "openblas_set_num_threads", "scipy_openblas_set_num_threads",
            "MKL_Set_Num_Threads")


def _loaded_blas_libraries():
    try:
        with open("/proc/self/maps") as fh:
            paths = {line.split()[-1] for line in fh if "blas" in line.lower()
                     or "mkl" in line.lower()}
    except OSError:
        return []
    return sorted(p for p in paths if p.startswith("/"))


def set_threads(count: int) -> int:
    """Set the thread count of every loaded OpenBLAS/MKL; returns how many libraries took it
    (0 where none could be found: the call is best effort)."""
    done = 0
    for path in _loaded_blas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _SETTERS:
            func = getattr(lib, name, None)
            if func is not None:
                func(ctypes.c_int(int(count)))
                done += 1
                break
    return done


def get_threads() -> int | None:
    """The thread count of the first loaded OpenBLAS (None where there is none)."""
    for path in _loaded_blas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("openblas_get_num_threads64_", "scipy_openblas_get_num_threads64_",
                     "openblas_get_num_threads", "scipy_openblas_get_num_threads"):
            func = getattr(lib, name, None)
            if func is not None:
                return int(func())
    return None
