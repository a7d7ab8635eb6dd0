"""The project installs as a wheel and flies from any directory: configs and shipped models
are package data, the codegen cache is in the user's cache directory (docs/architecture.md)."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from groundstation.station.recording import STEP_TOPIC
from quadcommon.logbook.run import open_run

ROOT = Path(__file__).resolve().parents[1]
TORCH = "torch==2.13.0"  # the CPU build on the machine's disk (a bare "torch" pulls CUDA)


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert result.returncode == 0, f"{cmd}:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.mark.slow
def test_the_wheel_installs_in_a_fresh_venv_and_flies_the_demo_from_elsewhere(tmp_path):
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
          "--quiet", "-w", str(dist), str(ROOT)], timeout=300)  # fmt: skip
    (wheel,) = dist.glob("l1_knode_mpc-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "quadcommon/configs/station/default.toml" in names
    assert "quadcommon/configs/controllers/l1_knode_mpc_int.toml" in names
    assert "groundstation/data/knode4_gs.json" in names
    assert not [n for n in names if n.startswith(("tests/", "bench/", "configs/"))]

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], timeout=120)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    _run([*pip, TORCH], timeout=600)
    _run([*pip, str(wheel)], timeout=600)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    result = _run(
        [str(venv / "bin" / "groundstation"), "demo", "--lockstep", "--headless",
         "--duration", "3", "--log-dir", "logs"],
        cwd=elsewhere, env=env, timeout=600,
    )  # fmt: skip
    kinds = {}
    for run_dir in (p for p in (elsewhere / "logs").iterdir() if p.is_dir()):
        run = open_run(run_dir)
        kinds[run.manifest["kind"]] = run
    assert set(kinds) == {"station", "emulator"}, result.stdout
    steps = kinds["station"][STEP_TOPIC]
    # take-off, settling and 3 s of trajectory at 100 Hz
    assert len(steps) > 300 and steps[-1].data["phase"] in ("land", "done"), result.stdout
    # Nothing was written inside the installed package (codegen goes to the user's cache).
    site = next((venv / "lib").glob("python3*/site-packages"))
    assert not list((site / "groundstation").rglob("*.so"))
    assert not (site / ".cache").exists()
