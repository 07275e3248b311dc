"""The software and machine a recording was made on, and where a replay's differs.

A recording's ``skein.environment`` metadata record holds :func:`environment`: the
versions of Skein, HiGHS, numpy, SciPy, OSQP and Python, the platform, the CPU and
its flags, numpy's SIMD paths in use and the BLAS kernel that threadpoolctl finds
loaded (OpenBLAS picks one per CPU at run time, ``OPENBLAS_CORETYPE`` overrides it).
Floating-point results can differ in the last digits between two of these, which is
why ``skein replay`` prints the differences beside its verdicts.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping
from importlib import metadata as importlib_metadata

METADATA_NAME = "skein.environment"
"""Name of the MCAP metadata record."""

ENV_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
            "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES")
"""Environment variables that change which numerical kernels run (recorded when set)."""

_PACKAGES = ("skein", "highspy", "numpy", "scipy", "osqp", "mcap")


def _version(dist: str) -> str:
    try:
        return importlib_metadata.version(dist)
    except importlib_metadata.PackageNotFoundError:
        return "not installed"


def _highs_version() -> str:
    import highspy

    h = highspy.Highs()  # type: ignore[no-untyped-call]  # highspy: untyped __init__
    return f"{h.version()} ({h.githash()})"


def _cpu() -> tuple[str, str]:
    """The CPU's model name and flags (``/proc/cpuinfo``; numpy's detection elsewhere)."""
    model = platform.processor() or platform.machine()
    flags: list[str] = []
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key in ("model name", "cpu model", "hardware") and model == platform.machine():
                    model = value.strip()
                elif key in ("flags", "features") and not flags:
                    flags = value.split()
    except OSError:
        pass
    if not flags:
        flags = [k.lower() for k, on in _numpy_cpu_features().items() if on]
    return model, " ".join(sorted(set(flags)))


def _numpy_cpu_features() -> dict[str, bool]:
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__  # type: ignore[no-redef]
    return dict(__cpu_features__)


def _numpy_simd() -> str:
    """numpy's baseline and the dispatched SIMD targets enabled at run time."""
    try:
        from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import (  # type: ignore[no-redef]
            __cpu_baseline__,
            __cpu_dispatch__,
        )
    on = _numpy_cpu_features()
    active = [t for t in __cpu_dispatch__ if on.get(t, False)]
    return f"baseline {' '.join(__cpu_baseline__) or '-'}; dispatch {' '.join(active) or '-'}"


def _blas() -> str:
    """The BLAS libraries loaded (numpy's and SciPy's) and the kernel each uses."""
    import numpy  # noqa: F401  (loads numpy's BLAS)
    import scipy.linalg  # noqa: F401  (loads SciPy's)
    from threadpoolctl import threadpool_info

    libs = []
    for info in threadpool_info():
        if info.get("user_api") != "blas":
            continue
        name = os.path.basename(str(info.get("filepath", "")))
        libs.append(f"{info.get('internal_api')} {info.get('version')} "
                    f"{info.get('architecture', '?')} ({name}, {info.get('num_threads')} threads)")
    return "; ".join(sorted(libs)) or "none found"


def environment() -> dict[str, str]:
    """This process's environment, as MCAP metadata (string keys and values)."""
    out = {p: _version(p) for p in _PACKAGES}
    out["highs"] = _highs_version()
    out["python"] = f"{platform.python_implementation()} {sys.version.split()[0]}"
    out["platform"] = platform.platform()
    out["machine"] = platform.machine()
    out["cpu"], out["cpu_flags"] = _cpu()
    out["numpy_simd"] = _numpy_simd()
    out["blas"] = _blas()
    for var in ENV_VARS:
        if var in os.environ:
            out[f"env.{var}"] = os.environ[var]
    return out


def differences(recorded: Mapping[str, str] | None, here: Mapping[str, str]) -> list[str]:
    """Where ``here`` differs from the recorded environment, one line each.

    ``recorded`` None (a recording made before environments were recorded) gives one
    line saying so.
    """
    if recorded is None:
        return ["environment: not recorded"]
    lines = []
    for key in sorted(set(recorded) | set(here)):
        unset = "unset" if key.startswith("env.") else "not known"
        a = recorded.get(key, unset)
        b = here.get(key, unset)
        if a == b:
            continue
        if key == "cpu_flags":
            ra, hb = set(a.split()), set(b.split())
            lines.append(f"cpu flags: {_few(ra - hb)} only where recorded, "
                         f"{_few(hb - ra)} only here")
        else:
            lines.append(f"{key}: {a} recorded, {b} here")
    return lines


def _few(flags: set[str], shown: int = 6) -> str:
    if not flags:
        return "none"
    names = sorted(flags)
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return f"{len(names)} ({', '.join(names[:shown])}{more})"
