"""BLAS and torch thread counts: read them, and limit them for the duration of a run.

On a machine with more runnable processes than cores, a multi-threaded OpenBLAS call waits for
its worker threads to be scheduled: a 20,000-element `ddot` or a small pivoted QR then takes
milliseconds instead of microseconds, and the figure measures the scheduler, not the method.
`adrctl bench` therefore runs with one BLAS thread and one torch thread by default (through the
libraries' own runtime calls, as threadpoolctl does; no environment variable is touched) and
restores the previous counts afterwards; `--threads 0` keeps the libraries' defaults.
"""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

_SET = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)
_GET = (
    "scipy_openblas_get_num_threads64_",
    "scipy_openblas_get_num_threads",
    "openblas_get_num_threads64_",
    "openblas_get_num_threads",
)
_CORE = (
    "scipy_openblas_get_corename64_",
    "scipy_openblas_get_corename",
    "openblas_get_corename64_",
    "openblas_get_corename",
)


@dataclass
class BlasLibrary:
    """One loaded OpenBLAS: its path and the runtime calls found in it."""

    path: str
    lib: Any
    set_threads: Any
    get_threads: Any
    corename: str | None

    @property
    def threads(self) -> int:
        """Current number of threads."""
        return int(self.get_threads())


def _first(lib: Any, names: tuple[str, ...]) -> Any:
    for name in names:
        func = getattr(lib, name, None)
        if func is not None:
            return func
    return None


def blas_libraries() -> list[BlasLibrary]:
    """The OpenBLAS libraries loaded in this process (numpy's and scipy's), from /proc/self/maps.

    Imports `scipy.linalg` first so that scipy's own copy is loaded too. Empty where the maps
    cannot be read (not Linux) or no OpenBLAS is loaded.
    """
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401

    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            paths = sorted(
                {
                    line.split()[-1]
                    for line in fh
                    if "openblas" in line.lower() and line.split()[-1].startswith("/")
                }
            )
    except OSError:
        return []
    out: list[BlasLibrary] = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        set_threads, get_threads = _first(lib, _SET), _first(lib, _GET)
        if set_threads is None or get_threads is None:
            continue
        get_threads.restype = ctypes.c_int
        set_threads.argtypes = [ctypes.c_int]
        core = _first(lib, _CORE)
        corename = None
        if core is not None:
            core.restype = ctypes.c_char_p
            raw = core()
            corename = raw.decode() if raw else None
        out.append(BlasLibrary(path, lib, set_threads, get_threads, corename))
    return out


def thread_state() -> dict[str, Any]:
    """Current thread counts of every OpenBLAS and of torch (when imported)."""
    state: dict[str, Any] = {
        "blas": [
            {
                "library": lib.path.rsplit("/", 1)[-1],
                "core_type": lib.corename,
                "threads": lib.threads,
            }
            for lib in blas_libraries()
        ]
    }
    if "torch" in sys.modules:
        state["torch"] = int(sys.modules["torch"].get_num_threads())
    return state


@contextmanager
def limit_threads(count: int, *, torch: bool = True) -> Iterator[dict[str, Any]]:
    """Run the block with `count` BLAS threads (and torch threads); `count <= 0`: no change.

    Yields the thread state in force inside the block. The previous counts are restored.
    """
    if count <= 0:
        yield thread_state()
        return
    libs = blas_libraries()
    before = [lib.threads for lib in libs]
    torch_mod = sys.modules.get("torch") if torch else None
    if torch and torch_mod is None:
        import importlib.util

        if importlib.util.find_spec("torch") is not None:
            import torch as torch_mod
    torch_before = int(torch_mod.get_num_threads()) if torch_mod is not None else None
    try:
        for lib in libs:
            lib.set_threads(int(count))
        if torch_mod is not None:
            torch_mod.set_num_threads(int(count))
        yield thread_state()
    finally:
        for lib, n in zip(libs, before, strict=True):
            lib.set_threads(n)
        if torch_mod is not None and torch_before is not None:
            torch_mod.set_num_threads(torch_before)


__all__ = ["BlasLibrary", "blas_libraries", "limit_threads", "thread_state"]
