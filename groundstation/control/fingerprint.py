"""The compute fingerprint: what decides the last bits of the controller's floats.

Two machines with equal fingerprints run the same instructions on the same inputs, so a
recorded flight replays on them bit for bit; where the fingerprints differ, the last bits
may differ too (docs/logs-and-replay.md, "What replays means"). A station run records its
fingerprint in the manifest (``extra.fingerprint``).

What is recorded, and why:

- ``cpu``: vendor, family, model, stepping, model name and SIMD flags. The compiled stage
  functions use ``-march=native``; OpenBLAS, PyTorch and NumPy pick their kernels by CPU.
- ``compiler`` (``cc --version``'s first line) and ``codegen_flags_override``
  (``$L1KNODE_CODEGEN_FLAGS``; the flags themselves live in ``configs/``, at the commit).
- ``numpy``, ``blas`` (NumPy's BLAS: name, version and, for OpenBLAS, the kernel it chose at
  run time), ``casadi``, ``torch`` with its CPU capability (the vector kernels ATen
  dispatches to) and thread count, ``python`` and ``libc`` (libm's ``exp``, ``tanh``).
- ``env``: the variables that steer threads and kernels (those set).
- ``kernel`` (the OS kernel release) is recorded for information only: it changes no float.
"""

from __future__ import annotations

import ctypes
import os
import platform
from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np
import torch

from groundstation.codegen import compiler_version, cpu_identity, find_compiler
from groundstation.codegen import flags_override as codegen_flags_override

__all__ = [
    "FINGERPRINT_VERSION",
    "INFORMATIONAL",
    "KERNEL_ENV_VARS",
    "compute_fingerprint",
    "fingerprint_differences",
]

FINGERPRINT_VERSION = 1
#: Environment variables that change thread counts or kernel choice (recorded when set).
KERNEL_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "OPENBLAS_CORETYPE",
    "OPENBLAS_L2_SIZE",
    "MKL_NUM_THREADS",
    "MKL_CBWR",
    "MKL_ENABLE_INSTRUCTIONS",
    "ATEN_CPU_CAPABILITY",
    "NPY_DISABLE_CPU_FEATURES",
)
#: Fingerprint keys recorded for a reader, not compared.
INFORMATIONAL = ("kernel",)
# OpenBLAS's "which kernel did you pick" entry point, under the names its builds export.
_CORENAME_SYMBOLS = (
    "scipy_openblas_get_corename64_",
    "scipy_openblas_get_corename",
    "openblas_get_corename64_",
    "openblas_get_corename",
)


def _numpy_blas_libraries() -> list[str]:
    """Paths of the OpenBLAS libraries NumPy loaded (``numpy.libs/``, from the memory map;
    SciPy may load its own, in ``scipy.libs/``, which NumPy's results do not use)."""
    own = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy")
    found: list[str] = []
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                path = line.rsplit(" ", 1)[-1].strip()
                if path.startswith(own) and "openblas" in os.path.basename(path).lower():
                    if path not in found:
                        found.append(path)
    except OSError:
        pass
    return found


def _openblas_core() -> str | None:
    """The kernel family OpenBLAS chose for this CPU (e.g. ``"Haswell"``), if it says."""
    for path in _numpy_blas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for symbol in _CORENAME_SYMBOLS:
            fn = getattr(lib, symbol, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode()
    return None


def _blas() -> dict[str, Any]:
    info = np.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {})
    out = {"name": info.get("name"), "version": info.get("version")}
    core = _openblas_core()
    if core is not None:
        out["core"] = core
    return out


def compute_fingerprint() -> dict[str, Any]:
    """This process's fingerprint (see the module docstring for the fields)."""
    compiler = find_compiler()
    override = codegen_flags_override()
    return {
        "fingerprint_version": FINGERPRINT_VERSION,
        "cpu": cpu_identity(),
        "compiler": compiler_version(compiler) if compiler else None,
        "codegen_flags_override": list(override) if override is not None else None,
        "numpy": np.__version__,
        "blas": _blas(),
        "casadi": ca.__version__,
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "libc": " ".join(platform.libc_ver()).strip(),
        "env": {k: os.environ[k] for k in KERNEL_ENV_VARS if k in os.environ},
        "kernel": platform.release(),
    }


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: value}


def fingerprint_differences(
    recorded: Mapping[str, Any] | None, current: Mapping[str, Any]
) -> list[str]:
    """What differs between two fingerprints, as ``"key: recorded -> current"`` lines.

    Empty means the two machines compute alike. A missing ``recorded`` (a log written before
    fingerprints existed) is one difference: such a log comes from an unknown machine.
    """
    if not recorded:
        return ["the log records no compute fingerprint"]
    a = {k: v for k, v in _flatten(recorded).items() if k.split(".")[0] not in INFORMATIONAL}
    b = {k: v for k, v in _flatten(current).items() if k.split(".")[0] not in INFORMATIONAL}
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(a.keys() | b.keys())
            if a.get(k) != b.get(k)]  # fmt: skip
