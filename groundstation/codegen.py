"""Compile CasADi functions to C with the machine's compiler, cached on disk by content hash.

The RTI back-ends spend their time evaluating the stage dynamics and their Jacobians; compiled
C is several times faster than CasADi's virtual machine. Compiling a 32-neuron KNODE stage
takes tens of seconds, so the shared library is cached under a key that hashes everything the
generated code depends on:

- the serialized CasADi functions (their expression graphs, with every constant baked in:
  nominal mass and inertia, dt, RK4 substeps, network *layout*; network weights and σ̂ are
  inputs, so online learning and L1 never recompile),
- the CasADi version, the compiler command, its version string, the flags and the CPU
  (vendor, family, model, stepping and SIMD flags: a VM reports a bare "AMD EPYC" for several
  generations, so the model name alone would let a ``-march=native`` library built for one
  load on another).

Cache directory: ``$L1KNODE_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/l1-knode-mpc/codegen``
(``~/.cache/l1-knode-mpc/codegen`` when ``XDG_CACHE_HOME`` is unset), so an installed wheel
never writes into its own package.
Compiler flags: ``$L1KNODE_CODEGEN_FLAGS`` (split like a shell line, e.g. ``"-O1"``), if set
and not empty, replaces the flags every config asks for; the replay tests use it to imitate
another machine (docs/logs-and-replay.md).
Writes are atomic (compile to a temporary name, then ``os.replace``), so two processes that
compile the same key at once both end up loading a complete library.

A machine without a C compiler (or with ``enabled=False``) gets the uncompiled CasADi
functions back and, once per process, a :class:`CodegenUnavailableWarning` that says why.
"""

from __future__ import annotations

import hashlib
import os
import platform
import re
import shlex
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = [
    "CACHE_ENV_VAR",
    "FLAGS_ENV_VAR",
    "STATS",
    "CodegenError",
    "CodegenStats",
    "CodegenUnavailableWarning",
    "bind_buffers",
    "cache_dir",
    "cache_key",
    "compile_functions",
    "compiler_version",
    "cpu_identity",
    "effective_flags",
    "find_compiler",
    "flags_override",
]

CACHE_ENV_VAR = "L1KNODE_CACHE_DIR"
FLAGS_ENV_VAR = "L1KNODE_CODEGEN_FLAGS"
_DEFAULT_FLAGS = ("-O1",)


class CodegenError(RuntimeError):
    """The compiler ran but failed; the message carries its output."""


class CodegenUnavailableWarning(RuntimeWarning):
    """No C compiler was found: the slower, uncompiled CasADi functions are used instead."""


@dataclass
class CodegenStats:
    """Process-wide counters, so tests and benchmarks can see what was compiled or loaded."""

    compiled: int = 0
    """Shared libraries built by running the compiler."""
    loaded_from_cache: int = 0
    """Shared libraries found in the cache and loaded without compiling."""
    uncompiled: int = 0
    """Requests served with uncompiled functions (no compiler, or codegen disabled)."""
    compile_time_s: float = 0.0
    """Wall time spent in the compiler, s."""
    keys: list[str] = field(default_factory=list)
    """Cache keys compiled in this process, in order."""


STATS = CodegenStats()
_warned_no_compiler = False


def cache_dir() -> Path:
    """Where compiled libraries live: ``$L1KNODE_CACHE_DIR``, else the user's cache directory
    (``$XDG_CACHE_HOME`` or ``~/.cache``) under ``l1-knode-mpc/codegen``."""
    env = os.environ.get(CACHE_ENV_VAR)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "l1-knode-mpc" / "codegen"


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set and found, else ``gcc`` or ``cc`` on PATH."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


@lru_cache(maxsize=8)
def compiler_version(compiler: str) -> str:
    """First line of ``compiler --version`` (the command itself if that fails); asked once
    per process and compiler (a study builds its controllers for every flight)."""
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30)
        return out.stdout.splitlines()[0] if out.stdout else compiler
    except (OSError, subprocess.SubprocessError):
        return compiler


def flags_override() -> tuple[str, ...] | None:
    """The flags ``$L1KNODE_CODEGEN_FLAGS`` imposes on every compile, or None if unset/empty."""
    text = os.environ.get(FLAGS_ENV_VAR, "").strip()
    return tuple(shlex.split(text)) if text else None


def effective_flags(flags: Sequence[str]) -> tuple[str, ...]:
    """The flags a compile asking for ``flags`` uses (the override wins)."""
    override = flags_override()
    return override if override is not None else tuple(flags)


# The instruction-set extensions that change which code a compiler (-march=native) or a
# kernel library (BLAS, PyTorch) picks; other /proc/cpuinfo flags (mitigations,
# virtualisation) differ between hosts of one CPU without changing a result.
_SIMD_FLAG = re.compile(r"^(sse|ssse|avx|fma|f16c|amx|bmi|adx|popcnt|lzcnt|abm|vaes|vpclmul|gfni)")
_CPU_KEYS = {"vendor_id": "vendor", "cpu family": "family", "model": "model",
             "model name": "model_name", "stepping": "stepping"}  # fmt: skip


def cpu_identity() -> dict[str, str | list[str]]:
    """The processor as far as it can change a float: vendor, family, model, model name,
    stepping and SIMD flags (Linux ``/proc/cpuinfo``, first processor; elsewhere
    :func:`platform.processor`). Read once per process; each call returns a fresh copy."""
    return {k: list(v) if isinstance(v, list) else v for k, v in _cpu_identity().items()}


@lru_cache(maxsize=1)
def _cpu_identity() -> dict[str, str | list[str]]:
    out: dict[str, str | list[str]] = {}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if not line.strip():
                    break  # end of the first processor's block
                key, _, value = (part.strip() for part in line.partition(":"))
                if key in _CPU_KEYS:
                    out[_CPU_KEYS[key]] = value
                elif key in ("flags", "Features"):
                    out["simd_flags"] = sorted(f for f in value.split() if _SIMD_FLAG.match(f))
    except OSError:
        pass
    if not out:
        out = {"model_name": platform.processor() or platform.machine()}
    return out


def cache_key(
    functions: Sequence[ca.Function], compiler: str, flags: Sequence[str] = _DEFAULT_FLAGS
) -> str:
    """Hash of what the generated library depends on (see the module docstring)."""
    h = hashlib.sha256()
    h.update(ca.__version__.encode())
    h.update(compiler_version(compiler).encode())
    h.update(" ".join(flags).encode())
    h.update(repr(sorted(cpu_identity().items())).encode())
    for fn in functions:
        h.update(fn.name().encode())
        h.update(fn.serialize().encode())
    return h.hexdigest()[:24]


#: Libraries loaded in this process, by prefix, function objects and compile context.
_LOADED: dict[tuple, tuple[tuple[ca.Function, ...], Path]] = {}


def compile_functions(
    prefix: str,
    functions: Sequence[ca.Function],
    *,
    enabled: bool = True,
    flags: Sequence[str] = _DEFAULT_FLAGS,
) -> dict[str, ca.Function]:
    """Return ``{name: function}`` for ``functions``, compiled to C and loaded from a library.

    ``prefix`` names the library file (``<prefix>_<key>.so``). Functions keep their names.
    First use compiles (and counts in :data:`STATS.compiled`); later uses, in this process or
    another, load the cached library (``STATS.loaded_from_cache``).
    """
    global _warned_no_compiler
    names = [fn.name() for fn in functions]
    if len(set(names)) != len(names):
        raise ValueError(f"functions to compile need distinct names, got {names}")
    compiler = find_compiler() if enabled else None
    if compiler is None:
        if enabled and not _warned_no_compiler:
            warnings.warn(
                "no C compiler found (set $CC or install gcc): the MPC uses uncompiled CasADi "
                "functions, which are several times slower",
                CodegenUnavailableWarning,
                stacklevel=2,
            )
            _warned_no_compiler = True
        STATS.uncompiled += 1
        return dict(zip(names, functions, strict=True))

    flags = effective_flags(flags)
    directory = cache_dir()
    # The same function objects again (a builder memoised per OCP): the library they were
    # loaded from, without serialising them for the key (docs/performance.md). The entry
    # holds the functions, so their ids are not reused while it exists.
    seen_key = (prefix, tuple(map(id, functions)), compiler, flags, str(directory))
    seen = _LOADED.get(seen_key)
    if seen is not None and seen[1].is_file():
        STATS.loaded_from_cache += 1
        return {name: ca.external(name, str(seen[1])) for name in names}
    key = cache_key(functions, compiler, flags)
    directory.mkdir(parents=True, exist_ok=True)
    lib = directory / f"{prefix}_{key}.so"
    if lib.is_file():
        STATS.loaded_from_cache += 1
    else:
        _build(lib, functions, compiler, flags)
        STATS.keys.append(key)
    _LOADED[seen_key] = (tuple(functions), lib)  # holds the functions, so ids stay theirs
    while len(_LOADED) > 64:
        _LOADED.pop(next(iter(_LOADED)))
    return {name: ca.external(name, str(lib)) for name in names}


def _build(lib: Path, functions: Sequence[ca.Function], compiler: str, flags: Sequence[str]):
    import time

    with tempfile.TemporaryDirectory(dir=lib.parent, prefix=".build_") as tmp:
        c_name = "gen.c"
        cg = ca.CodeGenerator(c_name, {"with_header": False})
        for fn in functions:
            cg.add(fn)
        cwd = os.getcwd()
        try:
            os.chdir(tmp)  # CodeGenerator writes into the working directory
            cg.generate()
        finally:
            os.chdir(cwd)
        tmp_lib = Path(tmp) / lib.name
        cmd = [compiler, "-shared", "-fPIC", *flags, str(Path(tmp) / c_name), "-o", str(tmp_lib)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        STATS.compile_time_s += time.perf_counter() - t0
        if proc.returncode != 0:
            raise CodegenError(f"compiling {lib.name} failed ({' '.join(cmd)}):\n{proc.stderr}")
        os.replace(tmp_lib, lib)
    STATS.compiled += 1


def bind_buffers(fn: ca.Function, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]):
    """A zero-argument evaluator of ``fn`` reading ``inputs`` and writing ``outputs`` in place."""
    buf, evaluate = fn.buffer()
    for name, arr in inputs.items():
        i = fn.index_in(name)
        if arr.size != fn.nnz_in(i):
            raise ValueError(f"{fn.name()}: input {name} needs {fn.nnz_in(i)} numbers")
        buf.set_arg(i, memoryview(arr))
    for name, arr in outputs.items():
        i = fn.index_out(name)
        if arr.size != fn.nnz_out(i):
            raise ValueError(f"{fn.name()}: output {name} needs {fn.nnz_out(i)} numbers")
        buf.set_res(i, memoryview(arr))
    # Keep the arrays alive as long as the evaluator.
    evaluate.keep = (buf, inputs, outputs)
    return evaluate
