"""The recorded flights replay on "another machine": imitated here by changing what decides
the last bits, in a subprocess (docs/logs-and-replay.md, "What replays means").

- ``codegen``: the compiled stage functions built with ``-O1`` instead of the configs'
  ``-O3 -march=native`` (``$L1KNODE_CODEGEN_FLAGS``), in a fresh cache directory;
- ``kernels``: one BLAS/OpenMP/torch thread, MKL's conditional-numerical-reproducibility
  mode ``COMPATIBLE``, ATen's vector kernels off (``ATEN_CPU_CAPABILITY=default``) and
  NumPy's AVX-512 dispatch off. (OPENBLAS_CORETYPE is left alone: it is set on some
  machines to keep older OpenBLAS builds correct.)

Each variant changes the compute fingerprint, so ``replay --check`` must choose the float32
standard, say why, and pass for every log.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from groundstation.experiments.testlogs import VARIANTS

DATA = Path(__file__).parent / "data" / "replay"

_CHECK_ALL = textwrap.dedent(
    """
    import json, sys
    from groundstation.station.replay import replay_run
    out = {}
    for d in sys.argv[1:]:
        r = replay_run(d, check=True)
        out[d] = {"standard": r.standard, "why": r.fingerprint_differences,
                  "compared": r.compared, "steps": r.steps, "max": r.max_abs_diff_mps2,
                  "first": r.first.text() if r.first else None}
    print(json.dumps(out))
    """
)

KERNEL_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "MKL_CBWR": "COMPATIBLE",
    "ATEN_CPU_CAPABILITY": "default",
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
}


def _check_under(env: dict[str, str]) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", _CHECK_ALL, *(str(DATA / v[0]) for v in VARIANTS)],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.splitlines()[-1])


def _assert_all_replay(results: dict, reason: str) -> None:
    assert len(results) == len(VARIANTS)
    for log, r in results.items():
        assert r["standard"] == "float32", (log, r["why"])
        assert any(reason in w for w in r["why"]), (log, r["why"])
        assert r["first"] is None, f"{log}: {r['first']}"
        # At least the takeoff is compared (online: up to its first update, step 16).
        assert r["compared"] >= 16, (log, r["compared"])
    # The variant really changed the arithmetic (else this proves nothing).
    assert max(r["max"] for r in results.values()) > 0.0


@pytest.mark.slow
def test_replays_with_other_codegen_flags_and_a_fresh_cache(tmp_path):
    results = _check_under({"L1KNODE_CODEGEN_FLAGS": "-O1", "L1KNODE_CACHE_DIR": str(tmp_path)})
    _assert_all_replay(results, "codegen_flags_override")
    assert list(tmp_path.glob("*.so")), "nothing was compiled into the fresh cache"


@pytest.mark.slow
def test_replays_with_other_blas_and_torch_kernel_settings():
    _assert_all_replay(_check_under(KERNEL_ENV), "env.MKL_CBWR")
