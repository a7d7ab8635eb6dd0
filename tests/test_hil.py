"""The SITL physical-experiment study (Figs. 6-8): quick profile, schema, resume, run log."""

from __future__ import annotations

import json
import math

from groundstation.experiments.hil import HIL_COLUMNS, load_hil_config, run_hil_study
from groundstation.experiments.results import read_rows
from quadcommon.config import find_config
from quadcommon.logbook.run import open_run


def test_quick_hil_study_writes_the_documented_outputs_and_resumes(tmp_path, monkeypatch):
    # The shipped quick profile with two controllers (the first payload attaches at 18.5 s).
    out, logs, quick = tmp_path / "hil", tmp_path / "logs", tmp_path / "hil_test.toml"
    original = find_config("hil", "study").read_text()
    text = original.replace(
        'controllers = ["mpc", "knode_mpc", "l1_mpc", "knode_mpc_online", '
        '"l1_knode_mpc_direct", "l1_knode_mpc_int"]',
        'controllers = ["mpc", "l1_knode_mpc_int"]',
    )
    assert text != original
    quick.write_text(text)
    assert load_hil_config(quick).controllers == ("mpc", "l1_knode_mpc_int")
    summary = run_hil_study(out, config=quick, quick=True, jobs=1, progress=False, log_root=logs)
    rows = read_rows(out / "flights.csv", HIL_COLUMNS)
    assert {r["controller"] for r in rows} == {"mpc", "l1_knode_mpc_int"}
    assert len(rows) == 2
    per = summary["experiments"]["payload"]["controllers"]
    assert per["l1_knode_mpc_int"]["median_rmse_m"] < per["mpc"]["median_rmse_m"]
    assert math.isfinite(per["mpc"]["mean_max_height_drop_m"])
    assert (out / "fig6_height.png").stat().st_size > 10_000
    assert (out / "fig7_rmse_box.png").stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    (run_dir,) = list(logs.iterdir())
    run = open_run(run_dir)
    assert len(run["/study/flights"]) == 2 and run.manifest["kind"] == "study"
    # Resume: nothing left to fly (a flight would take seconds; this is instant).
    monkeypatch.setattr(
        "groundstation.experiments.hil.hil_flight",
        lambda *a, **k: (_ for _ in ()).throw(AssertionError("flew again")),
    )
    run_hil_study(out, config=quick, quick=True, jobs=1, progress=False, log_root=None)
    assert len(read_rows(out / "flights.csv", HIL_COLUMNS)) == 2
