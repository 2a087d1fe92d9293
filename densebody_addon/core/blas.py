"""The BLAS NumPy loaded, asked through its own C entry points (no threadpoolctl): thread
count (a worker process that shares the cores with others wants one thread: two OpenBLAS
threads per process on a 2-core machine make every product wait for the other process's) and
the kernel family OpenBLAS picked."""
from __future__ import annotations

import ctypes

__all__ = ["core_name", "get_threads", "set_threads", "worker_environment"]


def _loaded_libraries():
    """ctypes handles of the BLAS libraries mapped into this process (Linux; none elsewhere)."""
    try:
        with open("/proc/self/maps") as fh:
            paths = {line.split()[-1] for line in fh if "blas" in line.lower()
                     or "mkl" in line.lower()}
    except OSError:
        return
    for path in sorted(p for p in paths if p.startswith("/")):
        try:
            yield ctypes.CDLL(path)
        except OSError:
            continue


def _entry_points(names):
    """For each loaded library, the first of ``names`` it exports."""
    for lib in _loaded_libraries():
        for name in names:
            func = getattr(lib, name, None)
            if func is not None:
                yield func
                break


def set_threads(count: int) -> int:
    """Set the thread count of every loaded OpenBLAS/MKL; returns how many libraries took it
    (0 where none could be found: the call is best effort)."""
    done = 0
    for func in _entry_points(("openblas_set_num_threads64_", "scipy_openblas_set_num_threads64_",
                               "openblas_set_num_threads", "scipy_openblas_set_num_threads",
                               "MKL_Set_Num_Threads")):
        func(ctypes.c_int(int(count)))
        done += 1
    return done


def get_threads() -> int | None:
    """The thread count of the first loaded OpenBLAS or MKL (None where there is none)."""
    for func in _entry_points(("openblas_get_num_threads64_", "scipy_openblas_get_num_threads64_",
                               "openblas_get_num_threads", "scipy_openblas_get_num_threads",
                               "MKL_Get_Max_Threads")):
        return int(func())
    return None


def core_name() -> str | None:
    """The kernel family the loaded OpenBLAS picked ("Haswell", "SkylakeX", ...), or None."""
    for func in _entry_points(("openblas_get_corename64_", "scipy_openblas_get_corename64_",
                               "openblas_get_corename", "scipy_openblas_get_corename")):
        func.restype = ctypes.c_char_p
        return func().decode()
    return None


def worker_environment(environ=None) -> dict:
    """Environment of a worker process: one BLAS thread (one worker per core). The kernel
    family stays the parent's (``OPENBLAS_CORETYPE`` as the user set it or not): another
    kernel rounds otherwise, and a worker's maps must have the bytes its parent's would."""
    import os
    base = os.environ if environ is None else environ
    return dict(base, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
