"""The machine a benchmark ran on: CPU, cores, load, Python, numpy's BLAS, library versions."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import platform
import sys
from typing import Any

#: Distributions whose versions are recorded (those not installed are reported as None).
PACKAGES = (
    "adrctl",
    "numpy",
    "scipy",
    "casadi",
    "qpsolvers",
    "daqp",
    "clarabel",
    "quadprog",
    "osqp",
    "piqp",
    "proxsuite",
    "torch",
    "gymnasium",
)

#: Environment variables that change BLAS/OpenMP threading or kernels; recorded, never set.
THREAD_VARIABLES = (
    "OPENBLAS_CORETYPE",
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "MKL_DEBUG_CPU_TYPE",
    "NVPL_BLAS_DEBUG_CPU_TYPE",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (else `platform.processor()`)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _blas() -> dict[str, Any]:
    """The BLAS of numpy: threadpoolctl's live view when installed, else the build config."""
    if importlib.util.find_spec("threadpoolctl") is not None:
        from threadpoolctl import threadpool_info  # type: ignore[import-not-found]

        return {"source": "threadpoolctl", "libraries": threadpool_info()}
    import numpy as np

    try:
        config = np.show_config(mode="dicts")
    except TypeError:  # numpy < 1.26: no dict mode
        return {"source": "numpy.show_config", "blas": "unknown (numpy < 1.26)"}
    deps = config.get("Build Dependencies", {}) if isinstance(config, dict) else {}
    blas = deps.get("blas", {})
    out: dict[str, Any] = {
        "source": "numpy.show_config",
        "name": blas.get("name"),
        "version": blas.get("version"),
        "configuration": blas.get("openblas configuration"),
    }
    out.update(_openblas_runtime(os.path.dirname(np.__file__)))
    return out


def _openblas_runtime(numpy_dir: str) -> dict[str, Any]:
    """Kernel (core type) and thread count of the OpenBLAS bundled with numpy, when found."""
    import ctypes
    import glob

    found = sorted(glob.glob(os.path.join(numpy_dir, os.pardir, "numpy.libs", "*openblas*")))
    if not found:
        return {}
    try:
        lib = ctypes.CDLL(found[0])
        corename = lib.scipy_openblas_get_corename64_
        threads = lib.scipy_openblas_get_num_threads64_
    except (OSError, AttributeError):
        return {}
    corename.restype = ctypes.c_char_p
    threads.restype = ctypes.c_int
    return {"core_type": corename().decode(), "threads": int(threads())}


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine_info() -> dict[str, Any]:
    """Everything that says where the numbers come from (JSON-compatible)."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 0
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = []
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "load_average": load,
        "python": sys.version.split()[0],
        "python_implementation": platform.python_implementation(),
        "blas": _blas(),
        "versions": {name: _version(name) for name in PACKAGES},
        "environment": {name: os.environ.get(name) for name in THREAD_VARIABLES},
    }
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        info["torch_threads"] = int(torch.get_num_threads())
    return info


def describe(info: dict[str, Any]) -> str:
    """One line for the human table."""
    blas = info["blas"]
    if blas.get("source") == "threadpoolctl":
        libs = blas.get("libraries") or [{}]
        blas_text = ", ".join(
            f"{lib.get('internal_api')} {lib.get('version')} ({lib.get('num_threads')} threads)"
            for lib in libs
        )
    else:
        blas_text = f"{blas.get('name')} {blas.get('version')}"
        if "core_type" in blas:
            blas_text += f" ({blas['core_type']} kernels, {blas['threads']} threads by default)"
    load = f"load {info['load_average']}"
    if info.get("load_average_end"):
        load += f" at the start, {info['load_average_end']} at the end"
    return (
        f"{info['cpu']}, {info['cores']} cores ({info['cores_usable']} usable), {load} "
        f"(1/5/15 min), {info['platform']}, Python {info['python']}, "
        f"numpy {info['versions']['numpy']} with {blas_text}"
    )


__all__ = ["PACKAGES", "THREAD_VARIABLES", "cpu_model", "describe", "machine_info"]
