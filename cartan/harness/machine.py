"""What machine a run was made on, and whether two machines compute bit for bit alike.

The same torch and numpy wheels pick their kernels by the CPU they find at run time: ATen's
vectorized kernels by ``torch.backends.cpu.get_cpu_capability()``, MKL's GEMM by the CPU's
vendor and instruction set (on a non-Intel CPU MKL takes a generic path and honours only
``MKL_CBWR=COMPATIBLE``), numpy's ufuncs by its dispatched SIMD targets (``AVX512_ICL``,
``X86_V4`` ...). Two machines that differ in any of these give results that agree to a few
parts in 1e10 at the start of training and drift apart with the updates
(``benchmarks/code_paths.py`` measures it; docs/results.md says what "reproduced" means).

:func:`describe` returns the record that ``summary.json`` keeps as ``platform``: the CPU (model,
vendor, family/model/stepping, the instruction sets that select kernels), torch's CPU
capability, numpy's SIMD targets, the versions of Python, glibc, cartan and the numerical
packages, the MKL and oneDNN builds, thread counts and the environment variables that steer
any of them. :func:`arithmetic_key` is the part of such a record that decides the arithmetic;
:func:`same_arithmetic` compares two records by it (False when either lacks it). Standard
library at import; torch and numpy are read only when :func:`describe` runs.
"""

from __future__ import annotations

import os
import platform
import re
import sys
from importlib import metadata

__all__ = ["describe", "arithmetic_key", "same_arithmetic", "STEERING_VARIABLES"]

# Environment variables that change which kernels or how many threads the libraries use.
STEERING_VARIABLES = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS",
                      "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "NPY_DISABLE_CPU_FEATURES",
                      "NPY_ENABLE_CPU_FEATURES", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                      "OPENBLAS_NUM_THREADS")

# CPU flags (as /proc/cpuinfo names them) that the libraries' dispatchers look at.
_ISA_FLAGS = ("sse4_2", "avx", "fma", "avx2", "avx512f", "avx512bw", "avx512vl", "avx512_vnni",
              "avx512_bf16", "avx512_fp16", "amx_tile")

_PACKAGES = ("cartan", "torch", "numpy", "mujoco", "gymnasium", "highway-env", "sympy")


def _cpuinfo() -> dict:
    """Model name, vendor, family/model/stepping and kernel-selecting flags of CPU 0 (Linux;
    elsewhere what :mod:`platform` knows)."""
    out = {"model": platform.processor() or platform.machine(), "vendor": "",
           "family_model_stepping": "", "isa": []}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            text = fh.read(200_000).split("\n\n")[0]
    except OSError:
        return out
    fields = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    out["model"] = fields.get("model name", out["model"])
    out["vendor"] = fields.get("vendor_id", "")
    out["family_model_stepping"] = "/".join(fields.get(k, "?") for k in
                                            ("cpu family", "model", "stepping"))
    flags = set(fields.get("flags", "").split())
    out["isa"] = [f for f in _ISA_FLAGS if f in flags]
    return out


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _torch() -> dict:
    import torch

    config = torch.__config__.show()
    mkl = re.search(r"Math Kernel Library Version ([^\s]+)", config)
    dnnl = re.search(r"MKL-DNN v([^\s]+)", config)
    return {"cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "mkl": mkl.group(1) if mkl else None, "onednn": dnnl.group(1) if dnnl else None,
            "threads": torch.get_num_threads(), "interop_threads": torch.get_num_interop_threads()}


def _numpy_simd() -> list[str]:
    """numpy's dispatched SIMD targets that this CPU (and NPY_*_CPU_FEATURES) enables."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # another numpy layout: say nothing rather than guess
        return []
    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def describe(threads_per_run: int | None = None) -> dict:
    """The platform record of this process (see the module docstring). ``threads_per_run``: the
    torch thread count the runs use, when the caller sets one (the experiment: 1)."""
    t = _torch()
    return {
        "cpu": _cpuinfo(),
        "cpu_count": os.cpu_count(),
        "torch_cpu_capability": t["cpu_capability"],
        "numpy_simd": _numpy_simd(),
        "mkl": t["mkl"], "onednn": t["onednn"],
        "threads": {"torch": t["threads"] if threads_per_run is None else threads_per_run,
                    "torch_interop": t["interop_threads"]},
        "environment": {v: os.environ[v] for v in STEERING_VARIABLES if v in os.environ},
        "python": platform.python_version(),
        "glibc": "-".join(platform.libc_ver()) or None,
        "system": f"{platform.system()} {platform.machine()}",
        "versions": {p: _version(p) for p in _PACKAGES},
        "byteorder": sys.byteorder,
    }


def arithmetic_key(record: dict | None) -> tuple | None:
    """What decides the bits a run computes: the CPU (vendor, model, family/model/stepping,
    flags), torch's capability, numpy's targets, the library builds and versions, torch's
    thread count per run and the steering variables (but the ``*_NUM_THREADS`` ones: the runs
    set torch's threads themselves). None for a record without them (an older summary.json)."""
    if not isinstance(record, dict) or "cpu" not in record:
        return None
    cpu = record.get("cpu") or {}
    steering = {k: v for k, v in (record.get("environment") or {}).items()
                if not k.endswith("_NUM_THREADS")}  # the runs set torch's threads themselves
    return (cpu.get("vendor"), cpu.get("model"), cpu.get("family_model_stepping"),
            tuple(cpu.get("isa") or ()), record.get("torch_cpu_capability"),
            tuple(record.get("numpy_simd") or ()), record.get("mkl"), record.get("onednn"),
            (record.get("threads") or {}).get("torch"), tuple(sorted(steering.items())),
            record.get("python"), record.get("glibc"),
            tuple(sorted((record.get("versions") or {}).items())))


def same_arithmetic(a: dict | None, b: dict | None) -> bool:
    """True when both records exist and describe the same arithmetic (bit-for-bit results are
    then expected); False otherwise, an unrecorded platform included."""
    ka, kb = arithmetic_key(a), arithmetic_key(b)
    return ka is not None and ka == kb
