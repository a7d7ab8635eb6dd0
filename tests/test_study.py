"""The simulation study's quick profile: schema, resume, and executors agreeing."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json

import pytest

from groundstation.control.controllers import build_controller
from groundstation.experiments.study import (
    CSV_COLUMNS,
    flight_key,
    flight_specs,
    load_study_config,
    read_rows,
    run_sim_study,
)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    summary = run_sim_study(out, quick=True, jobs=2, progress=False)
    return out, summary


@pytest.mark.slow
def test_quick_profile_writes_the_documented_schema(quick_run):
    out, summary = quick_run
    with (out / "flights.csv").open() as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == CSV_COLUMNS
        rows = list(reader)
    assert len(rows) == 12  # 1 case x 2 shapes x 1 radius x 1 speed x 6 controllers
    assert all(float(r["rmse_m"]) > 0 for r in rows)
    on_disk = json.loads((out / "summary.json").read_text())
    assert set(on_disk["mean_rmse"]) == {r["controller"] for r in rows}
    for per_case in on_disk["mean_rmse"].values():
        assert set(per_case) == {"case2", "overall"}
    assert "mpc" in on_disk["improvement_of_l1_knode_mpc_int"]
    assert (out / "fig3.png").stat().st_size > 10_000
    assert summary["flights"] == 12
    # Each of the 2 grid points has exactly one best controller.
    assert sum(on_disk["lowest_at_grid_points"]["case2"].values()) == 2
    assert all(int(r["fallbacks"]) == 0 for r in rows)  # lockstep budget: no overruns


def test_resume_skips_finished_flights(quick_run):
    out, _ = quick_run
    before = (out / "flights.csv").read_text()
    # Drop the last row as an interrupted run would, and cut the one before it mid-line.
    lines = before.splitlines(keepends=True)
    (out / "flights.csv").write_text("".join(lines[:-2]) + lines[-2][:15])
    assert len(read_rows(out / "flights.csv")) == len(lines) - 3
    run_sim_study(out, quick=True, jobs=2, progress=False)
    rows = read_rows(out / "flights.csv")
    assert len({r["key"] for r in rows}) == 12


def test_ray_executor_gives_the_same_rows(quick_run, tmp_path):
    if importlib.util.find_spec("ray") is None:
        pytest.skip("Ray is not installed (pip install '.[cluster]')")
    out, _ = quick_run
    run_sim_study(tmp_path, quick=True, executor="ray", progress=False)
    local = {r["key"]: r for r in read_rows(out / "flights.csv")}
    remote = {r["key"]: r for r in read_rows(tmp_path / "flights.csv")}
    assert local.keys() == remote.keys()
    for key, row in local.items():
        assert float(row["rmse_m"]) == float(remote[key]["rmse_m"])


def test_study_budget_reaches_the_mpc_and_the_flight_key(tmp_path):
    """The lockstep budget of the study config is what the flights' MPCs use, and is hashed."""
    cfg = load_study_config("sim_fig3")
    assert cfg.mpc_budget_s is not None and cfg.mpc_budget_s >= 1.0
    spec = flight_specs(cfg, quick=True, knode_path=str(tmp_path / "m.json"))[0]
    assert spec.mpc_budget_s == cfg.mpc_budget_s
    (tmp_path / "m.json").write_text("{}")
    other = dataclasses.replace(spec, mpc_budget_s=0.02)
    assert flight_key(spec) != flight_key(other)
    ctrl = build_controller("mpc", mpc_budget_s=7.5)
    assert ctrl.mpc.config.budget_s == 7.5
    assert build_controller("mpc").mpc.config.budget_s == 0.02  # configs/mpc/full_rti.toml
